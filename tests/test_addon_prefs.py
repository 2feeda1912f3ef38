"""Dependency status and installation (planarrecon_blender/dependencies.py, preferences.py), and that the
add-on enables without the engine's packages and says what is missing."""

from __future__ import annotations

import base64
import hashlib
import importlib
import subprocess
import sys
import textwrap
import zipfile

import pytest

bpy = pytest.importorskip("bpy")

from planarrecon_blender import dependencies as deps  # noqa: E402
from tests import test_addon_common as common  # noqa: E402


@pytest.fixture(scope="module")
def ext():
    return common.enabled_extension()


@pytest.fixture
def prefs(ext):
    p = bpy.context.preferences.addons[ext.package].preferences
    saved = (p.dependencies_directory, p.wheels_directory)
    yield p
    p.dependencies_directory, p.wheels_directory = saved


def make_wheel(folder, name: str = "planarrecon_probe_pkg", version: str = "1.0") -> str:
    """A minimal pure-Python wheel (the installer is tested offline with it)."""
    files = {f"{name}/__init__.py": b"VALUE = 42\n",
             f"{name}-{version}.dist-info/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n".encode(),
             f"{name}-{version}.dist-info/WHEEL":
                 b"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    record = ""
    for path, data in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        record += f"{path},sha256={digest},{len(data)}\n"
    record += f"{name}-{version}.dist-info/RECORD,,\n"
    files[f"{name}-{version}.dist-info/RECORD"] = record.encode()
    wheel = folder / f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        for path, data in files.items():
            zf.writestr(path, data)
    return name


def test_dependency_status_finds_installed_and_missing_modules():
    status = {s.dependency.module: s for s in deps.dependency_status()}
    assert status["numpy"].found and status["numpy"].version
    assert status["cv2"].found and status["cv2"].version == "4.11.0.86"
    ghost = deps.Dependency("planarrecon_no_such_module", "ghost-pkg", "ghost-pkg", True, "nothing")
    (s,) = deps.dependency_status((ghost,))
    assert not s.found and s.version is None
    assert deps.requirements_to_install(statuses=[s]) == ["ghost-pkg"]
    assert deps.missing_required([s]) == [ghost]
    assert "numpy" not in [d.module for d in deps.DEPENDENCIES if d.module not in deps.BUNDLED_MODULES]


def test_pip_commands_keep_blenders_numpy():
    cmds = deps.pip_commands(["scipy", "opencv-python-headless==4.11.0.86", "torch"], "/t",
                             extra_index_url="https://download.pytorch.org/whl/cpu", python="py")
    assert len(cmds) == 2
    plain, resolved = cmds
    assert plain[:3] == ["py", "-m", "pip"] and "--no-deps" in plain and "--target" in plain
    assert plain[-2:] == ["scipy", "opencv-python-headless==4.11.0.86"]
    assert "--no-deps" not in resolved and resolved[-1] == "torch"
    assert resolved[resolved.index("--extra-index-url") + 1] == "https://download.pytorch.org/whl/cpu"
    local = deps.pip_commands(["trimesh"], "/t", wheels_dir="/w", extra_index_url="x", python="py")
    assert local[0][local[0].index("--find-links") + 1] == "/w" and "--no-index" in local[0]


def test_missing_module_message_names_the_package():
    msg = deps.describe_missing_module(ModuleNotFoundError("No module named 'cv2'", name="cv2"))
    assert "opencv-python-headless" in msg and "Preferences" in msg


def test_install_from_local_wheels_folder(ext, prefs, tmp_path):
    wheels, target = tmp_path / "wheels", tmp_path / "site"
    wheels.mkdir()
    name = make_wheel(wheels)
    prefs.wheels_directory, prefs.dependencies_directory = str(wheels), str(target)
    try:
        assert bpy.ops.planarrecon.install_dependencies(source="LOCAL", requirements=name) == {"FINISHED"}
        assert (target / name / "__init__.py").is_file()
        assert sys.path.index(str(target)) > sys.path.index(next(p for p in sys.path if "site-packages" in p))
        assert importlib.import_module(name).VALUE == 42
        state = common.ext_module("preferences").INSTALL_STATE
        assert not state["running"] and not state["error"] and str(target) in state["message"]
    finally:
        deps.remove_from_sys_path(target)
        sys.modules.pop(name, None)


def test_install_errors_are_reported(ext, prefs, tmp_path):
    state = common.ext_module("preferences").INSTALL_STATE
    empty = tmp_path / "empty"
    empty.mkdir()
    prefs.wheels_directory, prefs.dependencies_directory = str(empty), str(tmp_path / "site")
    with pytest.raises(RuntimeError, match="pip failed"):
        bpy.ops.planarrecon.install_dependencies(source="LOCAL", requirements="planarrecon-not-in-folder")
    assert "pip failed" in state["error"] and state["log_tail"]
    prefs.wheels_directory = str(tmp_path / "no_such_folder")
    with pytest.raises(RuntimeError, match="Wheels folder not found"):
        bpy.ops.planarrecon.install_dependencies(source="LOCAL", requirements="x")
    assert not bpy.app.online_access  # the bpy module's default
    with pytest.raises(RuntimeError, match="Online access is disabled"):
        bpy.ops.planarrecon.install_dependencies(source="PYPI", requirements="x")


BLOCKED = ("cv2", "scipy", "torch", "trimesh", "xatlas", "tqdm")


def test_addon_enables_without_the_engine_dependencies(ext, tmp_path):
    """In a fresh process where torch, opencv, scipy, trimesh, xatlas and tqdm cannot be imported, the
    extension still enables and its preferences list them as missing; importing a sequence (numpy and
    Blender only) still works, and reconstructing says what to install."""
    seq = common.write_room_sequence(tmp_path / "room", n_frames=4)[0]
    script = textwrap.dedent(f"""
        import sys, importlib.abc
        BLOCKED = {BLOCKED!r}
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
                return None
        sys.meta_path.insert(0, Block())
        sys.path.insert(0, {str(common.ROOT)!r})
        import bpy
        from tests import test_addon_common as common
        ext = common.enabled_extension()
        assert hasattr(bpy.ops.planarrecon, "reconstruct")
        deps = common.ext_module("dependencies")
        missing = sorted(d.module for d in deps.missing_required())
        print("MISSING", missing)
        print("LOADED", sorted(m for m in BLOCKED if m in sys.modules))
        scene = common.clean_scene()
        for call in (lambda: bpy.ops.planarrecon.import_sequence(directory={str(seq)!r}),
                     lambda: bpy.ops.planarrecon.reconstruct()):
            try:
                call()
                print("NO ERROR")
            except RuntimeError as exc:
                print("ERROR", exc)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    out = done.stdout
    assert done.returncode == 0, out + done.stderr
    assert "MISSING ['cv2', 'scipy', 'torch', 'trimesh', 'xatlas']" in out
    assert "LOADED []" in out
    results = [line for line in out.splitlines() if line.startswith(("ERROR", "NO ERROR"))]
    assert results[0] == "NO ERROR", out
    assert results[1].startswith("ERROR") and "is not installed" in results[1] and "Install Dependencies" in results[1]


class FakeLayout:
    """Accepts the UILayout calls a draw() makes; prop() checks that the property exists."""

    def __init__(self, log):
        self.__dict__["log"] = log

    def prop(self, data, name, **kw):
        assert hasattr(data, name), f"{type(data).__name__} has no property {name!r}"
        self.log.append(("prop", name))
        return FakeLayout(self.log)

    def operator(self, idname, **kw):
        module, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, module), name), idname
        self.log.append(("operator", idname))
        return FakeLayout(self.log)

    def label(self, text="", **kw):
        self.log.append(("label", text))

    def progress(self, factor=0.0, type="BAR", text=""):
        self.log.append(("progress", factor, text))

    def __getattr__(self, name):  # row(), column(), box(), ...
        return lambda *a, **kw: FakeLayout(self.log)

    def __setattr__(self, name, value):  # alert, enabled, scale_y, use_property_split, ...
        self.__dict__[name] = value


class Drawer:
    def __init__(self, data=None):
        self.__dict__["_data"] = data
        self.__dict__["log"] = []
        self.__dict__["layout"] = FakeLayout(self.log)

    def __getattr__(self, name):
        return getattr(self._data, name)


def test_panels_and_preferences_draw(ext):
    scene = common.clean_scene()
    panels = common.ext_module("panels")
    settings = scene.planarrecon
    settings.sequence_path, settings.sequence_name, settings.frame_count = "/x/room", "room", 12
    run = bpy.context.window_manager.planarrecon_run
    for running in (False, True):
        run.running, run.progress, run.status = running, 0.5, "room: fragment 2"
        main = Drawer()
        panels.PLANARRECON_PT_main.draw(main, bpy.context)
        assert ("operator", "planarrecon.reconstruct") in main.log and ("operator", "planarrecon.import_sequence") in main.log
        assert any(e[0] == "progress" and e[1] == 0.5 for e in main.log) == running
        assert ("label", "room: 12 frames") in main.log
    run.running, run.status = False, ""
    sub = Drawer()
    panels.PLANARRECON_PT_settings.draw(sub, bpy.context)
    props = {e[1] for e in sub.log if e[0] == "prop"}
    assert {"geometry", "device", "keyframe_mode", "keyframe_translation_m", "keyframe_rotation_deg", "voxel_size_m",
            "texel_size_m",
            "lowpoly_tolerance_m", "create_cameras"} <= props
    prefs = bpy.context.preferences.addons[ext.package].preferences
    pd = Drawer(prefs)
    type(prefs).draw(pd, bpy.context)
    labels = [e[1] for e in pd.log if e[0] == "label"]
    assert any(t.startswith("Dependencies: ") for t in labels) and any(t.startswith("Install folder: ") for t in labels)
    assert sum(e == ("operator", "planarrecon.install_dependencies") for e in pd.log) == 2
