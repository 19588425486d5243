"""NBF: neural precomputed radiance transfer for Blender. register() / unregister() only.

The package's modules are imported inside them, so this file also imports on its own (pytest
imports a rootdir's __init__.py as a plain module when the checkout's folder name is not a valid
package name, as in a clone into `ci-clone`)."""
import bpy


def _classes():
    from . import operators, panels

    return operators.CLASSES + panels.CLASSES


def register():
    from . import panels
    from .operators import live, properties

    # idempotent: a second register() (reload scripts, re-enable) first undoes the first
    if getattr(bpy.types.Scene, "nbf", None) is not None or hasattr(bpy.types, "NBF_OT_bake_transport"):
        unregister()
    panels.preferences.add_site_packages_to_path()
    for cls in _classes():
        bpy.utils.register_class(cls)
    properties.register_properties()
    live.register_handlers()
    from .operators import common

    common.remove_ended_sessions()  # the temporary folders of sessions a crash or a kill ended


def unregister():
    from .operators import common, live, neural, properties

    common.stop_running_jobs()  # Blender drops a running modal job of an unregistered class without cancel()
    neural.stop_workers()  # a training worker never outlives the extension
    live.unregister_handlers()
    properties.unregister_properties()
    for cls in reversed(_classes()):
        # by name, so classes of a previous import of this module (reload scripts) go too
        registered = cls if cls.is_registered else getattr(bpy.types, cls.__name__, None)
        if registered is not None and getattr(registered, "is_registered", False):
            bpy.utils.unregister_class(registered)
