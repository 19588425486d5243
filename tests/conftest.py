"""Shared fixtures. Pure-core tests import nbf_addon directly; bpy tests use the `blender` fixture."""
import os
import sys
import tempfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

_EXTENSION = None


def extension_module():
    """The repository imported as the package `nbf` (as Blender imports an extension), registered once."""
    global _EXTENSION
    if _EXTENSION is None:
        import importlib

        import bpy  # noqa: F401  (mathutils needs bpy first)

        parent = tempfile.mkdtemp(prefix="nbf-ext-")
        os.symlink(ROOT, os.path.join(parent, "nbf"))
        sys.path.insert(0, parent)
        _EXTENSION = importlib.import_module("nbf")
        _EXTENSION.register()
    return _EXTENSION


@pytest.fixture
def blender(tmp_path):
    """A clean, empty Blender file with NBF registered; yields bpy."""
    import bpy

    ext = extension_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types.Scene, "nbf"):
        ext.register()
    ext.operators.common.RUNNING.clear()  # a test's driven modal job left unfinished runs no more
    bpy.context.scene.nbf.cache_dir = str(tmp_path / "cache") + os.sep
    yield bpy
