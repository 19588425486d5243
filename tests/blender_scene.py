"""Builds NBF's embedded default scene (nbf_addon.scenes) in Blender, and a Cycles world for it."""
import numpy as np

import bpy

from nbf_addon import envmap, scenes


def mesh_object(mesh: scenes.MeshData, albedo=None, scale=1.0):
    me = bpy.data.meshes.new(mesh.name)
    me.from_pydata((mesh.vertices * scale).tolist(), [], mesh.triangles.tolist())
    if mesh.uv is not None:
        layer = me.uv_layers.new(name="UVMap")
        layer.uv.foreach_set("vector", mesh.uv.reshape(-1).astype(np.float32))
    me.polygons.foreach_set("use_smooth", [mesh.smooth] * len(me.polygons))
    me.update()
    obj = bpy.data.objects.new(mesh.name, me)
    bpy.context.scene.collection.objects.link(obj)
    mat = bpy.data.materials.new(f"{mesh.name} material")
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    mat.node_tree.nodes.remove(bsdf)
    diffuse = mat.node_tree.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (*(albedo or mesh.albedo), 1.0)
    out = mat.node_tree.nodes["Material Output"]
    mat.node_tree.links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
    me.materials.append(mat)
    return obj


def default_scene(scale=1.0):
    """(receivers, occluders) as Blender objects; the receivers are selected and active."""
    receivers, occluders = scenes.default_scene()
    recv = [mesh_object(m, scale=scale) for m in receivers]
    occ = [mesh_object(m, scale=scale) for m in occluders]
    for o in bpy.context.scene.objects:
        o.select_set(o in recv)
    bpy.context.view_layer.objects.active = recv[0]
    return recv, occ


def load_env(name="courtyard"):
    return bpy.data.images.load(envmap.bundled_hdri(name), check_existing=True)


def cycles_world(image, rotation):
    """Texture Coordinate (Generated) -> Mapping (POINT, rotation) -> Environment Texture (docs/conventions.md, *Rotation*)."""
    world = bpy.data.worlds.new("NBF test world")
    bpy.context.scene.world = world
    world.use_nodes = True
    nt = world.node_tree
    coord = nt.nodes.new("ShaderNodeTexCoord")
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.vector_type = 'POINT'
    mapping.inputs["Rotation"].default_value = rotation
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = image
    bg = nt.nodes["Background"]
    nt.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    return world


def cycles_diffuse_bake(obj, size, samples, bake_type='DIFFUSE'):
    """Cycles `bake_type` {DIRECT, COLOR} bake of obj into a size x size float image -> (size*size, 4)."""
    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    image = bpy.data.images.new("cycles_bake", size, size, alpha=True, float_buffer=True)
    mat = obj.material_slots[0].material
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = image
    mat.node_tree.nodes.active = node
    bake = scene.render.bake
    bake.margin = 0
    bake.use_clear = True
    bake.target = 'IMAGE_TEXTURES'
    for o in scene.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.bake(type=bake_type, pass_filter={'DIRECT', 'COLOR'})
    px = np.empty(size * size * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    mat.node_tree.nodes.remove(node)
    return px.reshape(-1, 4)
