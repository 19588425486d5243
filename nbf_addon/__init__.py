"""NBF core: spherical maths, baking, shading and IO on plain numpy data.

Nothing in this package imports bpy; the Blender layer lives in ../operators and ../panels.
"""
FORMAT_VERSION = 1
