"""Add-on preferences: dependency status and installation (from PyPI or from a local folder of wheels).

The engine's packages (torch, scipy, opencv, trimesh, xatlas; optionally tqdm) are installed with pip into
the extension's user folder (``bpy.utils.extension_path_user``), which is appended to ``sys.path``.
Nothing here imports those packages; the add-on enables without them and the panel says what is missing.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import dependencies as deps

ADDON_PACKAGE = __package__

#: the last install: shown in the preferences; not saved
INSTALL_STATE: dict = {"running": False, "message": "", "error": "", "log_tail": ""}
_STATUS_CACHE: list | None = None


def preferences(context=None):
    """This add-on's AddonPreferences, or None when the add-on was registered without addon_utils."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return None if addon is None else addon.preferences


def default_dependencies_directory(create: bool = False) -> str:
    """The extension's user folder for installed packages (kept across add-on upgrades)."""
    try:
        return bpy.utils.extension_path_user(ADDON_PACKAGE, path="site-packages", create=create)
    except ValueError:  # installed as a legacy add-on, not an extension
        path = bpy.utils.user_resource("CONFIG", path=os.path.join("planarrecon_blender", "site-packages"),
                                       create=create)
        return path


def dependencies_directory(context=None, create: bool = False) -> str:
    prefs = preferences(context)
    custom = bpy.path.abspath(prefs.dependencies_directory) if prefs and prefs.dependencies_directory else ""
    if custom:
        if create:
            os.makedirs(custom, exist_ok=True)
        return os.path.abspath(custom)
    return default_dependencies_directory(create=create)


def ensure_dependency_path(context=None) -> None:
    """Make packages installed by this add-on importable (cheap; call before importing the engine)."""
    deps.add_to_sys_path(dependencies_directory(context))


def cached_status(refresh: bool = False) -> list:
    global _STATUS_CACHE
    if refresh or _STATUS_CACHE is None:
        _STATUS_CACHE = deps.dependency_status()
    return _STATUS_CACHE


def _tail(text: str, lines: int = 12) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


class PLANARRECON_OT_install_dependencies(bpy.types.Operator):
    """Install the Python packages the reconstruction engine needs into the add-on's user folder"""

    bl_idname = "planarrecon.install_dependencies"
    bl_label = "Install Dependencies"
    bl_options = {"REGISTER", "INTERNAL"}

    source: EnumProperty(name="Source", items=(
        ("PYPI", "PyPI", "Download from the Python Package Index (needs online access)"),
        ("LOCAL", "Local Wheels", "Install offline from a folder of .whl files"),
    ), default="PYPI")
    requirements: StringProperty(
        name="Requirements", options={"SKIP_SAVE"},
        description="Space-separated pip requirements; empty = the missing dependencies")
    include_optional: BoolProperty(name="Include Optional", options={"SKIP_SAVE"},
                                   description="Also install the optional packages (tqdm)")

    _process = None
    _timer = None
    _commands: list = []
    _log_path = ""

    def _plan(self, context):
        """(commands, target) or None after reporting why nothing can run."""
        INSTALL_STATE["error"] = ""
        prefs = preferences(context)
        include_optional = self.include_optional or bool(prefs and prefs.install_optional)
        requirements = self.requirements.split() or deps.requirements_to_install(
            include_optional=include_optional, statuses=cached_status(refresh=True))
        if not requirements:
            self.report({"INFO"}, "All dependencies are installed")
            return None
        wheels_dir = None
        if self.source == "LOCAL":
            wheels_dir = bpy.path.abspath(prefs.wheels_directory) if prefs else ""
            if not wheels_dir or not os.path.isdir(wheels_dir):
                self._fail(f"Wheels folder not found: {wheels_dir or '(not set)'}; set it in the add-on preferences")
                return None
        elif not bpy.app.online_access:
            self._fail("Online access is disabled (Preferences > System > Network > Allow Online Access); "
                       "enable it or install from a local folder of wheels")
            return None
        python = sys.executable
        if not deps.pip_available(python):
            ensure = subprocess.run([python, "-m", "ensurepip", "--upgrade"], capture_output=True, text=True)
            if ensure.returncode != 0:
                self._fail("pip is not available in Blender's Python and ensurepip failed: "
                           + _tail(ensure.stdout + ensure.stderr, 3))
                return None
        target = dependencies_directory(context, create=True)
        extra_index = (prefs.torch_index_url.strip() or None) if prefs else None
        return deps.pip_commands(requirements, target, wheels_dir=wheels_dir, python=python,
                                 extra_index_url=extra_index), target

    def _fail(self, message: str) -> None:
        INSTALL_STATE.update(running=False, error=message, message="")
        self.report({"ERROR"}, message)

    def _succeed(self, target: str) -> None:
        deps.add_to_sys_path(target)
        status = cached_status(refresh=True)
        missing = deps.missing_required(status)
        message = "Installed into " + target + ("" if not missing else
                                                "; still missing: " + ", ".join(d.module for d in missing))
        INSTALL_STATE.update(running=False, error="", message=message)
        self.report({"INFO"}, message)

    def execute(self, context):
        plan = self._plan(context)
        if plan is None:
            return {"CANCELLED"} if INSTALL_STATE["error"] else {"FINISHED"}
        commands, target = plan
        INSTALL_STATE.update(running=True, error="", message="Installing ...", log_tail="")
        log = ""
        for command in commands:
            done = subprocess.run(command, capture_output=True, text=True)
            log += done.stdout + done.stderr
            if done.returncode != 0:
                INSTALL_STATE["log_tail"] = _tail(log)
                self._fail(f"pip failed (exit code {done.returncode}): {_tail(done.stdout + done.stderr, 4)}")
                return {"CANCELLED"}
        INSTALL_STATE["log_tail"] = _tail(log)
        self._succeed(target)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        plan = self._plan(context)
        if plan is None:
            return {"CANCELLED"} if INSTALL_STATE["error"] else {"FINISHED"}
        self._commands, self._target = list(plan[0]), plan[1]
        INSTALL_STATE.update(running=True, error="", message="Installing ...", log_tail="")
        fd, self._log_path = tempfile.mkstemp(prefix="planarrecon_pip_", suffix=".log")
        os.close(fd)
        self._start_next()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _start_next(self) -> None:
        command = self._commands.pop(0)
        log = open(self._log_path, "a", encoding="utf-8")
        self._process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, text=True)
        log.close()

    def _read_log(self) -> str:
        try:
            return Path(self._log_path).read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        INSTALL_STATE["log_tail"] = _tail(self._read_log())
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        code = self._process.poll()
        if code is None:
            return {"RUNNING_MODAL"}
        if code == 0 and self._commands:
            self._start_next()
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        if code != 0:
            self._fail(f"pip failed (exit code {code}): {_tail(self._read_log(), 4)}")
            return {"CANCELLED"}
        self._succeed(self._target)
        return {"FINISHED"}

    def cancel(self, context):
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
        INSTALL_STATE.update(running=False, error="Installation cancelled")


class PLANARRECON_OT_refresh_dependencies(bpy.types.Operator):
    """Check again which dependencies can be imported"""

    bl_idname = "planarrecon.refresh_dependencies"
    bl_label = "Refresh"
    bl_options = {"INTERNAL"}

    def execute(self, context):
        ensure_dependency_path(context)
        missing = deps.missing_required(cached_status(refresh=True))
        self.report({"INFO"}, "All required dependencies found" if not missing
                    else "Missing: " + ", ".join(d.module for d in missing))
        return {"FINISHED"}


def draw_dependency_status(layout, statuses) -> None:
    """Rows of found / missing dependencies."""
    col = layout.column(align=True)
    for s in statuses:
        dep = s.dependency
        row = col.row()
        if s.found:
            row.label(text=f"{dep.module} {s.version or ''}".strip(), icon="CHECKMARK")
            row.label(text=dep.purpose)
        else:
            row.alert = dep.required
            row.label(text=f"{dep.module}: missing" + ("" if dep.required else " (optional)"),
                      icon="ERROR" if dep.required else "INFO")
            row.label(text=f"pip: {dep.requirement}")


class PlanarReconPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    dependencies_directory: StringProperty(
        name="Install Folder", subtype="DIR_PATH",
        description="Where dependencies are installed; empty = the extension's user folder")
    wheels_directory: StringProperty(
        name="Wheels Folder", subtype="DIR_PATH",
        description="A folder of .whl files (e.g. from 'pip download') to install from without network")
    install_optional: BoolProperty(
        name="Include Optional Packages", description="Also install the optional packages (tqdm)")
    torch_index_url: StringProperty(
        name="PyTorch Index",
        description="Extra package index for PyTorch, e.g. https://download.pytorch.org/whl/cpu for a "
                    "CPU-only build (much smaller than the default CUDA build from PyPI); empty = PyPI only")

    def draw(self, context):
        layout = self.layout
        statuses = cached_status()
        box = layout.box()
        header = box.row()
        missing = deps.missing_required(statuses)
        header.label(text="Dependencies: " + ("all required packages found" if not missing
                                              else f"{len(missing)} required package(s) missing"),
                     icon="CHECKMARK" if not missing else "ERROR")
        header.operator(PLANARRECON_OT_refresh_dependencies.bl_idname, text="", icon="FILE_REFRESH")
        draw_dependency_status(box, statuses)
        box.label(text="Install folder: " + dependencies_directory(context))
        box.prop(self, "dependencies_directory")
        box.prop(self, "install_optional")
        box.prop(self, "torch_index_url")
        row = box.row(align=True)
        row.enabled = not INSTALL_STATE["running"]
        sub = row.row(align=True)
        sub.enabled = bool(bpy.app.online_access)
        op = sub.operator(PLANARRECON_OT_install_dependencies.bl_idname, text="Install from PyPI", icon="URL")
        op.source = "PYPI"
        op = row.operator(PLANARRECON_OT_install_dependencies.bl_idname, text="Install from Wheels Folder",
                          icon="FILE_FOLDER")
        op.source = "LOCAL"
        box.prop(self, "wheels_directory")
        if not bpy.app.online_access:
            box.label(text="Online access is disabled: install from a wheels folder, or allow it in System > Network",
                      icon="INFO")
        if INSTALL_STATE["running"]:
            box.label(text=INSTALL_STATE["message"] or "Installing ...", icon="TIME")
        if INSTALL_STATE["error"]:
            row = box.row()
            row.alert = True
            row.label(text=INSTALL_STATE["error"], icon="ERROR")
        elif INSTALL_STATE["message"]:
            box.label(text=INSTALL_STATE["message"], icon="INFO")
        if INSTALL_STATE["log_tail"]:
            col = box.column(align=True)
            for line in INSTALL_STATE["log_tail"].splitlines()[-6:]:
                col.label(text=line)


classes = (PLANARRECON_OT_install_dependencies, PLANARRECON_OT_refresh_dependencies, PlanarReconPreferences)


def register() -> None:
    for cls in classes:
        bpy.utils.register_class(cls)
    deps.add_to_sys_path(default_dependencies_directory(create=False))


def unregister() -> None:
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
