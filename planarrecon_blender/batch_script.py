"""Headless batch inside Blender:

    blender -b -P <path>/batch_script.py -- SEQ... --out DIR [--glb] [--geometry auto] [--no-cameras]
        [--camera-height M]

Writes <name>.blend (and .glb) per sequence and summary.json into DIR; exits non-zero when any
sequence failed (the others are still written). Uses the installed PlanarRecon extension when
there is one (so its installed dependencies are found), else the package this script lives in.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path


def _installed_extension() -> str | None:
    """Module name of an installed, enable-able PlanarRecon extension (bl_ext.<repo>.planarrecon_blender)."""
    try:
        import addon_utils
    except ImportError:
        return None
    for mod in addon_utils.modules(refresh=False):
        if mod.__name__.startswith("bl_ext.") and mod.__name__.endswith(".planarrecon_blender"):
            addon_utils.enable(mod.__name__, default_set=False, handle_error=None)
            return mod.__name__
    return None


def _package_here() -> str:
    """Import the package this script belongs to: the extension folder (core/ and operators/ inside)
    or the development tree (core/ and operators/ beside the package folder)."""
    here = Path(__file__).resolve().parent
    if here.name == "planarrecon_blender" or (here / "blender_manifest.toml").is_file():
        if str(here.parent) not in sys.path:
            sys.path.insert(0, str(here.parent))
    package = importlib.import_module(here.name)
    if not (Path(package.__file__).parent / "operators").is_dir() and (here.parent / "operators").is_dir():
        package.__path__.append(str(here.parent))  # development tree
    return package.__name__


def main(argv: list[str] | None = None) -> int:
    import bpy  # noqa: F401 - only inside Blender (or with the bpy module)

    if __package__:
        package = __package__
    else:
        package = _installed_extension() or _package_here()
    batch = importlib.import_module(package + ".operators.batch")
    return batch.main(argv)


if __name__ == "__main__":
    try:
        code = main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    except Exception:  # noqa: BLE001 - any failure must reach the exit code
        import traceback

        traceback.print_exc()
        code = 2
    sys.stdout.flush()
    # In Blender, sys.exit inside -P ends the process with this code; with the bpy module it ends Python.
    sys.exit(code)
