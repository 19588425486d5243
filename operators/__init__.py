"""The Blender layer: scene extraction and operators. Imports bpy, never torch at import time."""
from . import bake_transport, neural, properties, shade

CLASSES = properties.CLASSES + bake_transport.CLASSES + shade.CLASSES + neural.CLASSES
