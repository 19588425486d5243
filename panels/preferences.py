"""Add-on preferences: which optional Python modules Blender can import, and installing them."""
import importlib.util
import os
import subprocess
import sys

import bpy

# module name -> pip requirement
DEPENDENCIES = {
    "embreex": "embreex",
    "OpenEXR": "OpenEXR",
    "torch": "torch",
    "safetensors": "safetensors",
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


def available(module: str) -> bool:
    # find_spec, not import: drawing the preferences must not import torch
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


class NBF_OT_install_dependencies(bpy.types.Operator):
    """Install the missing Python modules into this extension's user folder with pip"""

    bl_idname = "nbf.install_dependencies"
    bl_label = "Install Missing Modules"
    bl_options = {'REGISTER', 'INTERNAL'}

    @classmethod
    def poll(cls, context):
        if not bpy.app.online_access:
            cls.poll_message_set("Online access is disabled: enable it in Preferences > System > Network")
            return False
        return any(not available(m) for m in DEPENDENCIES)

    def execute(self, context):
        missing = [req for mod, req in DEPENDENCIES.items() if not available(mod)]
        target = site_packages()
        cmd = [sys.executable, "-m", "pip", "install", "--upgrade", "--target", target, *missing]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as e:
            self.report({'ERROR'}, f"cannot run pip: {e}")
            return {'CANCELLED'}
        if r.returncode:
            last = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["unknown error"]
            self.report({'ERROR'}, f"pip failed: {last[0]}")
            return {'CANCELLED'}
        add_site_packages_to_path()
        importlib.invalidate_caches()
        self.report({'INFO'}, f"Installed {', '.join(missing)} into {target}")
        return {'FINISHED'}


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
        col.operator(NBF_OT_install_dependencies.bl_idname, icon='IMPORT')


CLASSES = (NBF_OT_install_dependencies, NBF_AddonPreferences)
