"""Python dependencies of the engine inside Blender: what is needed, what is found, how to install it.

Pure Python (no bpy): status checks use ``importlib.util.find_spec`` and package metadata, so
nothing heavy is imported. Packages are installed with pip into a private folder that is
*appended* to ``sys.path``: modules Blender bundles (numpy) always win over copies there.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import sys
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Dependency:
    """One importable module the engine uses and the pip requirement that provides it."""

    module: str
    requirement: str
    distribution: str
    required: bool
    purpose: str


# numpy is bundled with Blender and is never installed here (a second numpy would break bpy).
DEPENDENCIES: tuple[Dependency, ...] = (
    Dependency("numpy", "numpy", "numpy", True, "arrays (bundled with Blender)"),
    Dependency("scipy", "scipy", "scipy", True, "KD-trees, assignment, geometry"),
    Dependency("cv2", "opencv-python-headless==4.11.0.86", "opencv-python-headless", True,
               "image decoding and resampling (4.11 is the last release for numpy 1.x)"),
    Dependency("trimesh", "trimesh", "trimesh", True, "mesh export"),
    Dependency("xatlas", "xatlas", "xatlas", True, "UV atlases"),
    Dependency("torch", "torch", "torch", True, "TSDF fusion, stereo and the neural backend (large download)"),
    Dependency("tqdm", "tqdm", "tqdm", False, "progress bars on the command line"),
)
BUNDLED_MODULES = frozenset({"numpy"})
#: requirements that need their own dependencies resolved (everything else depends on numpy only)
WITH_DEPENDENCIES = frozenset({"torch"})


@dataclass
class DependencyStatus:
    dependency: Dependency
    found: bool
    version: str | None
    location: str | None


def module_found(module: str) -> bool:
    """True when ``module`` can be imported (it is not imported)."""
    if module in sys.modules:
        return True
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def dependency_status(dependencies: tuple[Dependency, ...] = DEPENDENCIES) -> list[DependencyStatus]:
    """Whether each dependency is importable, with its installed version and folder (no imports)."""
    importlib.invalidate_caches()
    out = []
    for dep in dependencies:
        found = module_found(dep.module)
        version = location = None
        if found:
            try:
                version = importlib.metadata.version(dep.distribution)
            except importlib.metadata.PackageNotFoundError:
                version = getattr(sys.modules.get(dep.module), "__version__", None)
            try:
                spec = importlib.util.find_spec(dep.module)
                if spec is not None and spec.origin:
                    origin = Path(spec.origin)
                    location = str(origin.parent.parent if spec.submodule_search_locations else origin.parent)
            except (ImportError, ValueError):
                pass
        out.append(DependencyStatus(dep, found, version, location))
    return out


def missing_required(statuses: list[DependencyStatus] | None = None) -> list[Dependency]:
    statuses = dependency_status() if statuses is None else statuses
    return [s.dependency for s in statuses if s.dependency.required and not s.found]


def dependency_for_module(module_name: str | None) -> Dependency | None:
    """The dependency providing top-level module ``module_name`` ('cv2.typing' -> cv2), if known."""
    if not module_name:
        return None
    top = module_name.split(".")[0]
    return next((d for d in DEPENDENCIES if d.module == top), None)


def describe_missing_module(exc: ModuleNotFoundError) -> str:
    """A user-facing message for an engine import that failed on a missing module."""
    dep = dependency_for_module(exc.name)
    where = "Edit > Preferences > Add-ons > PlanarRecon > Install Dependencies"
    if dep is None:
        return f"Python module {exc.name!r} is missing ({exc}); install it into Blender's Python ({where})"
    return (f"Python package {dep.requirement.split('==')[0]} (module {dep.module}, for {dep.purpose}) "
            f"is not installed: {where}")


def add_to_sys_path(folder: str | os.PathLike) -> bool:
    """Append ``folder`` to sys.path (after Blender's own modules) if it exists; True when added."""
    folder = os.path.abspath(os.fspath(folder))
    if not os.path.isdir(folder) or folder in sys.path:
        return False
    sys.path.append(folder)
    importlib.invalidate_caches()
    return True


def remove_from_sys_path(folder: str | os.PathLike) -> None:
    folder = os.path.abspath(os.fspath(folder))
    while folder in sys.path:
        sys.path.remove(folder)


def requirements_to_install(include_optional: bool = False,
                            statuses: list[DependencyStatus] | None = None) -> list[str]:
    """pip requirements of the dependencies that are missing (numpy never: Blender bundles it)."""
    statuses = dependency_status() if statuses is None else statuses
    return [s.dependency.requirement for s in statuses
            if not s.found and s.dependency.module not in BUNDLED_MODULES
            and (s.dependency.required or include_optional)]


def pip_commands(requirements: list[str], target: str | os.PathLike, wheels_dir: str | os.PathLike | None = None,
                 python: str | None = None, extra_index_url: str | None = None) -> list[list[str]]:
    """The pip command lines that install ``requirements`` into ``target``.

    Requirements whose only dependency is numpy are installed with --no-deps (numpy comes from
    Blender); the ones in WITH_DEPENDENCIES get their dependencies resolved in a second call.
    ``wheels_dir``: install offline from that folder of wheels (--no-index --find-links).
    ``extra_index_url``: an extra package index for the resolved call (e.g. PyTorch's CPU-only index).
    """
    python = python or sys.executable
    base = [python, "-m", "pip", "install", "--disable-pip-version-check", "--no-input", "--upgrade",
            "--target", os.fspath(target)]
    if wheels_dir:
        base += ["--no-index", "--find-links", os.fspath(wheels_dir)]
    plain = [r for r in requirements if _req_name(r) not in WITH_DEPENDENCIES]
    resolved = [r for r in requirements if _req_name(r) in WITH_DEPENDENCIES]
    commands = []
    if plain:
        commands.append(base + ["--no-deps"] + plain)
    if resolved:
        extra = ["--extra-index-url", extra_index_url] if extra_index_url and not wheels_dir else []
        commands.append(base + extra + resolved)
    return commands


def _req_name(requirement: str) -> str:
    for sep in ("==", ">=", "<=", "~=", "!=", ">", "<", "[", " ", ";"):
        requirement = requirement.split(sep)[0]
    return requirement.strip().lower()


def pip_available(python: str | None = None) -> bool:
    """True when ``python -m pip`` can run (checked for this interpreter without a subprocess)."""
    if python is None or os.path.realpath(python) == os.path.realpath(sys.executable):
        return module_found("pip")
    return True
