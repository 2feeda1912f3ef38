"""Build the installable Blender extension: dist/planarrecon_blender-<version>.zip.

The zip holds planarrecon_blender/ at its root (blender_manifest.toml, __init__.py, ...) with the
engine (core/) and the operators (operators/) as subpackages, as Blender extensions need relative
imports inside one package. __pycache__, compiled and hidden files are left out. The zip is then
checked with Blender's own extension validator (blender_ext.py from the bpy wheel, or --blender-ext).

    python build_addon.py [--out dist] [--blender-ext PATH] [--no-validate]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
ADDON_DIR = "planarrecon_blender"
#: (source folder relative to the repository root, folder inside the zip)
SOURCES = ((ADDON_DIR, ""), ("core", "core"), ("operators", "operators"))
EXCLUDED_DIRS = {"__pycache__", ".git", ".venv", "tests", ".pytest_cache", ".mypy_cache"}
EXCLUDED_SUFFIXES = (".pyc", ".pyo", ".zip", ".blend1", ".blend2", ".orig", ".rej", ".swp")


def read_manifest(root: Path = ROOT) -> dict:
    with open(root / ADDON_DIR / "blender_manifest.toml", "rb") as f:
        return tomllib.load(f)


def addon_files(root: Path = ROOT) -> list[tuple[Path, str]]:
    """(file on disk, name inside the zip) of every file that goes into the extension, sorted."""
    out = []
    for source, prefix in SOURCES:
        base = root / source
        if not base.is_dir():
            raise FileNotFoundError(f"{base}: missing folder for the add-on build")
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = sorted(d for d in dirnames if d not in EXCLUDED_DIRS and not d.startswith("."))
            for name in sorted(filenames):
                if name.startswith(".") or name.endswith(EXCLUDED_SUFFIXES):
                    continue
                path = Path(dirpath) / name
                rel = path.relative_to(base).as_posix()
                out.append((path, f"{prefix}/{rel}" if prefix else rel))
    names = [n for _, n in out]
    duplicates = {n for n in names if names.count(n) > 1}
    if duplicates:
        raise ValueError(f"files collide inside the zip: {sorted(duplicates)}")
    return out


def build_zip(root: Path = ROOT, out_dir: Path | None = None) -> Path:
    """Write the extension zip atomically and return its path."""
    manifest = read_manifest(root)
    out_dir = Path(out_dir) if out_dir is not None else root / "dist"
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    tmp = target.with_name(f".{target.name}.partial")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for path, arcname in addon_files(root):
            zf.write(path, arcname)
    os.replace(tmp, target)
    return target


def find_blender_ext() -> Path | None:
    """blender_ext.py, Blender's extension command line, from the installed bpy wheel (if any)."""
    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.origin:
        return None
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    return found[-1] if found else None


def validate_zip(zip_path: Path, blender_ext: Path) -> tuple[bool, str]:
    """Run ``blender_ext.py validate`` on the zip; (passed, its output)."""
    done = subprocess.run([sys.executable, str(blender_ext), "validate", str(zip_path)],
                          capture_output=True, text=True)
    output = (done.stdout + done.stderr).strip()
    return done.returncode == 0 and "error" not in output.lower(), output


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default: dist/)")
    parser.add_argument("--blender-ext", type=Path, help="path of blender_ext.py (default: from the bpy wheel)")
    parser.add_argument("--no-validate", action="store_true", help="skip Blender's extension validator")
    args = parser.parse_args(argv)
    zip_path = build_zip(ROOT, args.out)
    with zipfile.ZipFile(zip_path) as zf:
        count = len(zf.namelist())
    print(f"built {zip_path} ({count} files, {zip_path.stat().st_size / 1024:.0f} KiB)")
    if args.no_validate:
        return 0
    blender_ext = args.blender_ext or find_blender_ext()
    if blender_ext is None or not Path(blender_ext).is_file():
        print("validation skipped: blender_ext.py not found (install bpy==5.0.1 or pass --blender-ext)",
              file=sys.stderr)
        return 3
    ok, output = validate_zip(zip_path, Path(blender_ext))
    print(output)
    print("extension validate: " + ("passed" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
