"""Add-on preferences: which optional Python modules Blender can import, and installing them."""
import importlib.util
import os
import subprocess
import sys
import threading

import bpy

from ..operators import common

# module name -> pip requirement, pinned as requirements.txt pins them (a test keeps them equal)
DEPENDENCIES = {
    "embreex": "embreex==4.4.0.post1",
    "OpenEXR": "OpenEXR==3.5.3",
    "torch": "torch==2.15.0",
    "safetensors": "safetensors==0.8.0",
}
WHY = {
    "embreex": "fast ray tracing for the bake (else mathutils BVHTree, about 40x slower a thread, on one thread)",
    "OpenEXR": "reading and writing EXR files",
    "torch": "training and neural inference",
    "safetensors": "model weights",
}


def _package():
    return __package__.rsplit(".", 1)[0]


def site_packages() -> str:
    """The extension's user folder for installed modules (survives extension updates)."""
    try:
        return bpy.utils.extension_path_user(_package(), path="site-packages", create=True)
    except (ValueError, AttributeError):  # a legacy add-on install, or an unregistered package
        return os.path.join(bpy.utils.user_resource('SCRIPTS', path="nbf_site_packages"))


def add_site_packages_to_path():
    path = site_packages()
    if os.path.isdir(path) and path not in sys.path:
        sys.path.append(path)


def _found_at(module: str) -> str | None:
    """Where Blender's Python would import `module` from (a file or a package folder), or None.
    find_spec, not import: drawing the preferences must not import torch."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    return spec.origin or next(iter(spec.submodule_search_locations or ()), None) or module


INCOMPLETE = ".nbf-install-incomplete"  # in site_packages(): the modules of an install that did not finish


def incomplete() -> set[str]:
    """The modules an install started and did not finish (Esc, a failure, Blender quitting): pip
    may have left part of one, which find_spec finds, but which cannot be imported whole."""
    try:
        with open(os.path.join(site_packages(), INCOMPLETE)) as f:
            return {line.strip() for line in f if line.strip()}
    except OSError:
        return set()


def _mark_incomplete(modules) -> None:
    """Record the modules an install is about to write (kept until it finishes)."""
    folder = site_packages()
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, INCOMPLETE), "w") as f:
        f.write("".join(f"{m}\n" for m in sorted(set(modules) | incomplete())))


def _mark_complete() -> None:
    try:
        os.remove(os.path.join(site_packages(), INCOMPLETE))
    except FileNotFoundError:
        pass


def available(module: str) -> bool:
    """Whether Blender's Python can import `module`, and it is not what an unfinished install left
    in the extension's folder (the same module installed elsewhere, by hand, is found)."""
    where = _found_at(module)
    if where is None:
        return False
    if module in incomplete():
        folder = os.path.abspath(site_packages())
        try:
            return os.path.commonpath([folder, os.path.abspath(where)]) != folder
        except ValueError:  # on another drive (Windows): not in the folder
            return True
    return True


STATUS = {"line": ""}  # the running install's last pip line, shown in the preferences


def pip_command(missing: list[str]) -> list[str]:
    # no version check: its "[notice] To update, run: ... pip install --upgrade pip" comes after
    # an ERROR line, and Blender's own pip is usually older than the newest
    return [sys.executable, "-m", "pip", "install", "--disable-pip-version-check", "--upgrade", "--target",
            site_packages(), *missing]


class NBF_OT_install_dependencies(bpy.types.Operator):
    """Install the missing Python modules into this extension's user folder with pip (Esc cancels)"""

    bl_idname = "nbf.install_dependencies"
    bl_label = "Install Missing Modules"
    bl_options = {'REGISTER', 'INTERNAL'}
    # while it runs it is one of common.RUNNING's jobs, of no scene: NBF's jobs wait for it (a
    # training worker would import a half-written torch), and unregister() stops it
    busy_note = "installing Python modules (Preferences)"

    @classmethod
    def poll(cls, context):
        if not bpy.app.online_access:
            cls.poll_message_set("Online access is disabled: enable it in Preferences > System > Network")
            return False
        if common.RUNNING:  # pip would rewrite modules that a running job's worker imports
            installing = all(isinstance(job, NBF_OT_install_dependencies) for job in list(common.RUNNING))
            cls.poll_message_set("Already installing (Esc cancels)" if installing
                                 else "An NBF job is running: wait for it, or cancel it (Esc)")
            return False
        return any(not available(m) for m in DEPENDENCIES)

    def _missing(self):
        return [req for mod, req in DEPENDENCIES.items() if not available(mod)]

    def _start_marks(self, missing: list[str]) -> None:
        modules = {mod for mod, req in DEPENDENCIES.items() if req in missing}
        try:
            _mark_incomplete(modules)
        except OSError:  # pip itself will say why it cannot write there
            pass

    def _finished(self, code: int, lines: list[str], missing: list[str]):
        if code:  # what pip wrote of these modules stays marked incomplete
            said = [ln.strip() for ln in lines if ln.strip()]
            # pip's own reason (its last ERROR line), not a notice or hint printed after it
            errors = [ln for ln in said if ln.startswith("ERROR:")]
            self.report({'ERROR'}, f"pip failed: {(errors or said or ['unknown error'])[-1]}")
            return {'CANCELLED'}
        _mark_complete()
        add_site_packages_to_path()
        importlib.invalidate_caches()
        self.report({'INFO'}, f"Installed {', '.join(missing)} into {site_packages()}")
        return {'FINISHED'}

    def execute(self, context):
        """Blocking: scripts and background mode."""
        missing = self._missing()
        self._start_marks(missing)
        try:
            r = subprocess.run(pip_command(missing), capture_output=True, text=True)
        except OSError as e:
            self.report({'ERROR'}, f"cannot run pip: {e}")
            return {'CANCELLED'}
        return self._finished(r.returncode, (r.stdout + r.stderr).splitlines(), missing)

    # ---- modal: pip in a child process, its lines shown as they come, Esc stops it
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        return self._begin(context)

    def _begin(self, context):
        self._missing_reqs = self._missing()
        self._start_marks(self._missing_reqs)
        try:
            self._proc = subprocess.Popen(pip_command(self._missing_reqs), stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True, bufsize=1)
        except OSError as e:
            self.report({'ERROR'}, f"cannot run pip: {e}")
            return {'CANCELLED'}
        self._lines = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        STATUS["line"] = "Starting pip (Esc cancels)"
        wm = self._wm = context.window_manager
        self._scene_pointer = None  # as common.RUNNING's jobs keep theirs: this one has no scene
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        common.RUNNING.add(self)
        return {'RUNNING_MODAL'}

    def _read(self):
        for line in self._proc.stdout:
            self._lines.append(line.rstrip())
            STATUS["line"] = line.strip()[:120]

    def _end(self, context):
        common.RUNNING.discard(self)
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        STATUS["line"] = ""
        _redraw(context)

    def _stop(self, context):
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._end(context)

    def cancel(self, context):
        """Blender drops the modal (a file load, quit): stop pip."""
        self._stop(context)

    def modal(self, context, event):
        if event.type == 'ESC':
            self._stop(context)
            self.report({'WARNING'}, "Install cancelled; run it again to finish (the modules it had started "
                                     "read as missing until then)")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        _redraw(context)
        if self._proc.poll() is None:
            return {'RUNNING_MODAL'}
        self._reader.join(5)
        self._end(context)
        return self._finished(self._proc.returncode, self._lines, self._missing_reqs)


def _redraw(context) -> None:
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen is not None else ()):
        area.tag_redraw()


class NBF_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = _package()

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.label(text="Python modules in Blender's Python:")
        for mod in DEPENDENCIES:
            ok = available(mod)
            row = col.row()
            row.label(text=f"{mod}: {'found' if ok else 'missing'}", icon='CHECKMARK' if ok else 'ERROR')
            row.label(text=WHY[mod])
        col.separator()
        col.label(text=f"Install folder: {site_packages()}")
        if not bpy.app.online_access:
            col.label(text="Online access is off (Preferences > System > Network): install by hand", icon='INFO')
        if STATUS["line"]:
            col.label(text=f"Installing: {STATUS['line']} (Esc cancels)", icon='TIME')
        col.operator(NBF_OT_install_dependencies.bl_idname, icon='IMPORT')


CLASSES = (NBF_OT_install_dependencies, NBF_AddonPreferences)
