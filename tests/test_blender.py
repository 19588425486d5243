"""The Blender layer under the bpy module: operators, errors, materials, panel, registration."""
import json
import os

import numpy as np
import pytest

from nbf_addon import envmap, scenes, sphere
from nbf_addon.bake import BakeJob
from nbf_addon.shade import ReferenceShader, relative_rmse


def setup_scene(bpy, size=16, n=8, scale=1.0, env="courtyard", rotation=(0.3, -0.2, 0.9)):
    import blender_scene

    recv, occ = blender_scene.default_scene(scale=scale)
    sc = bpy.context.scene
    sc.nbf.texture_size = size
    sc.nbf.direction_res = n
    sc.nbf.rotation = rotation
    if env:
        sc.nbf.env_image = blender_scene.load_env(env)
    return recv, occ


def scene_camera(bpy, location=(0.0, -5.0, 3.0)):
    """A camera at `location`, made the scene camera (the glossy texels are shaded toward it)."""
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location = location
    bpy.context.scene.camera = cam
    return cam


def collection_instance(bpy, size, location, name="Instance"):
    """(cube, empty): a cube in a collection that is not in the scene, and an Empty instancing that
    collection into the scene (only the instance is in the scene)."""
    source = bpy.data.collections.new("Source")
    bpy.ops.mesh.primitive_cube_add(size=size, location=location)
    cube = bpy.context.active_object
    for c in list(cube.users_collection):
        c.objects.unlink(cube)
    source.objects.link(cube)
    empty = bpy.data.objects.new(name, None)
    empty.instance_type, empty.instance_collection = 'COLLECTION', source
    bpy.context.scene.collection.objects.link(empty)
    return cube, empty


def pixels(bpy, name):
    img = bpy.data.images[name]
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(-1, 4)


def test_bake_and_shade_match_the_core_library(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert os.path.isfile(bpy.path.abspath(recv[0].nbf.bake_file))
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    px = pixels(bpy, "NBF_Plane")
    # the same scene through the core library directly
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(16)
    job = BakeJob(s, scenes.all_triangles(receivers + occluders), np.full((len(s.texel_index), 3), 0.8, np.float32), 8)
    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("courtyard"))).radiance
    rotation = sphere.euler_xyz_matrix((0.3, -0.2, 0.9))
    # Shade's light: the rotation of a finer exact splat, its integral kept (docs/conventions.md,
    # *Environment import*); within 1% of the full splat's shading
    light = envmap.FastRotation(equirect, 8, preserve_energy=True).light(rotation)
    reference = ReferenceShader(job.run())
    expected = reference.shade(light)
    assert np.allclose(px[s.texel_index, :3], expected, rtol=1e-4, atol=1e-6)
    splat = reference.shade(envmap.equirect_to_octahedral(equirect, 8, rotation))
    assert relative_rmse(px[s.texel_index, :3], splat) < 0.01
    assert np.all(px[:, 3] == 1.0)  # the plane covers its whole UV square


def test_result_is_wired_into_the_material_and_albedo_survives_a_rebake(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    mat = recv[0].material_slots[0].material
    nodes = mat.node_tree.nodes
    out = nodes["NBF Output"]
    assert out.is_active_output and not nodes["Material Output"].is_active_output
    assert nodes["NBF Texture"].image == bpy.data.images["NBF_Plane"]
    assert out.inputs["Surface"].links[0].from_node == nodes["NBF Emission"]
    # a second bake still reads the Diffuse BSDF's albedo, not the NBF emission
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    assert not any("albedo" in r for r in [bpy.context.scene.nbf.last_report])
    # back to the material's own output, and to NBF again
    assert bpy.ops.nbf.show_own_material() == {'FINISHED'}
    assert nodes["Material Output"].is_active_output and not out.is_active_output
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert out.is_active_output and not nodes["Material Output"].is_active_output
    # the result is linear with straight alpha; settings changed by hand are put back at the next
    # shade, which writes the same pixels either way
    image = bpy.data.images["NBF_Plane"]
    assert (image.colorspace_settings.name, image.alpha_mode) == ('Linear Rec.709', 'STRAIGHT')
    before = np.array(image.pixels[:])
    image.colorspace_settings.name, image.alpha_mode = 'sRGB', 'PREMUL'
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert (image.colorspace_settings.name, image.alpha_mode) == ('Linear Rec.709', 'STRAIGHT')
    np.testing.assert_array_equal(np.array(image.pixels[:]), before)


def test_albedo_from_slots_and_image_texture(blender):
    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    plane = recv[0]
    # two material slots: triangle 0 red Diffuse, triangle 1 Principled with a green image texture
    red = plane.material_slots[0].material
    red.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value = (1.0, 0.0, 0.0, 1.0)
    green = bpy.data.materials.new("green")
    green.use_nodes = True
    tex = green.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = bpy.data.images.new("green", 4, 4, float_buffer=True)
    tex.image.pixels.foreach_set(np.tile([0.0, 0.5, 0.0, 1.0], 16).astype(np.float32))
    green.node_tree.links.new(tex.outputs["Color"], green.node_tree.nodes["Principled BSDF"].inputs["Base Color"])
    plane.data.materials.append(green)
    plane.data.polygons[1].material_index = 1
    env = bpy.data.images.new("white", 8, 4, float_buffer=True)
    env.pixels.foreach_set(np.ones(8 * 4 * 4, np.float32))
    bpy.context.scene.nbf.env_image = env
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    px = pixels(bpy, "NBF_Plane").reshape(16, 16, 4)
    # triangle 0 (below the diagonal u > v) is red, triangle 1 green, far from the occluders' footprint
    assert px[1, 14, 0] > 0.5 and px[1, 14, 1] == 0
    assert px[14, 1, 1] > 0.25 and px[14, 1, 0] == 0


def _red_blue_texture(bpy, material, socket="Base Color"):
    """An image texture into a Principled BSDF's `socket`: its left half red, its right half blue."""
    tex = material.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = bpy.data.images.new("red_blue", 64, 4, float_buffer=True)
    px = np.zeros((4, 64, 4), np.float32)
    px[:, :32] = (1.0, 0.0, 0.0, 1.0)
    px[:, 32:] = (0.0, 0.0, 1.0, 1.0)
    tex.image.pixels.foreach_set(px.ravel())
    bsdf = material.node_tree.nodes.new("ShaderNodeBsdfPrincipled")
    out = next(n for n in material.node_tree.nodes if n.type == 'OUTPUT_MATERIAL')
    material.node_tree.links.new(bsdf.outputs[0], out.inputs["Surface"])
    material.node_tree.links.new(tex.outputs["Color"], bsdf.inputs[socket])
    return tex


def _baked_albedo(bpy, obj):
    import conftest

    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    bake = conftest.extension_module().nbf_addon.bake.BakeResult.load(bpy.path.abspath(obj.nbf.bake_file))
    return bake.albedo


def test_an_image_texture_is_read_in_its_own_uv_map_not_the_baked_one(blender):
    """A lightmap UV map active for the bake, the texture mapped by the render-active map (what
    Cycles reads for an unlinked Vector) onto the red half: the albedo is red, not half blue."""
    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    plane = recv[0]
    mesh = plane.data
    texture_map = mesh.uv_layers[0]
    lightmap = mesh.uv_layers.new(name="Lightmap")  # a copy of the 0..1 layout
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    texture_map.uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2)
    uv[:, 0] = 0.05 + 0.4 * uv[:, 0]  # the texture's map: the red half only
    texture_map.uv.foreach_set("vector", uv.ravel())
    mesh.uv_layers.active = lightmap  # the map NBF bakes into
    texture_map.active_render = True
    _red_blue_texture(bpy, plane.material_slots[0].material)
    albedo = _baked_albedo(bpy, plane)
    assert np.allclose(albedo, (1.0, 0.0, 0.0), atol=1e-3)
    # a UV Map node naming the lightmap instead: read there (the lightmap spans both halves)
    tex = plane.material_slots[0].material.node_tree.nodes["Image Texture"]
    node = plane.material_slots[0].material.node_tree.nodes.new("ShaderNodeUVMap")
    node.uv_map = "Lightmap"
    link = plane.material_slots[0].material.node_tree.links.new(node.outputs["UV"], tex.inputs["Vector"])
    albedo = _baked_albedo(bpy, plane)  # the material changed: baked again
    assert (albedo[:, 2] > 0.5).any() and (albedo[:, 0] > 0.5).any()
    link.is_muted = True  # a muted link is none: the render-active map again
    assert np.allclose(_baked_albedo(bpy, plane), (1.0, 0.0, 0.0), atol=1e-3)


def test_every_unsaved_paint_edit_and_a_colour_space_change_re_bake(blender):
    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    plane = recv[0]
    tex = _red_blue_texture(bpy, plane.material_slots[0].material)
    before = _baked_albedo(bpy, plane)
    for value in (0.25, 0.5):  # two strokes, the image dirty after the first: each counts
        px = np.array(tex.image.pixels[:], np.float32).reshape(4, 64, 4)
        px[:, :32, 1] = value
        tex.image.pixels.foreach_set(px.ravel())
        tex.image.update()
        assert tex.image.is_dirty
        albedo = _baked_albedo(bpy, plane)
        assert "unchanged" not in bpy.context.scene.nbf.last_report
        assert np.isclose(albedo[:, 1].max(), value, atol=1e-3)
    assert not np.array_equal(before, albedo)
    tex.image.pack()  # saved into the file: no longer dirty, so no pixel crc stands in for the colour space
    assert not tex.image.is_dirty
    _baked_albedo(bpy, plane)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and "unchanged" in bpy.context.scene.nbf.last_report
    tex.image.colorspace_settings.name = 'Non-Color'
    assert not tex.image.is_dirty
    _baked_albedo(bpy, plane)
    assert "unchanged" not in bpy.context.scene.nbf.last_report  # baked again (float pixels: the same albedo)


def test_uv_faces_outside_the_unit_square_are_said(blender):
    """UDIM-like tiles: NBF bakes the 0-1 square, and says so rather than baking part silently."""
    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    mesh = recv[0].data
    layer = mesh.uv_layers.active
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    layer.uv.foreach_get("vector", uv)
    moved = uv.reshape(-1, 2).copy()
    moved[list(mesh.polygons[0].loop_indices), 0] += 1.0  # one face in the next tile
    layer.uv.foreach_set("vector", moved.ravel())
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert "reach outside the 0-1 UV square" in bpy.context.scene.nbf.last_notes
    moved = uv.reshape(-1, 2) + np.float32(1.0)  # every face in the next tile
    layer.uv.foreach_set("vector", moved.ravel())
    with pytest.raises(RuntimeError, match="its UV faces lie outside the 0-1 UV square"):
        bpy.ops.nbf.bake_transport()


def test_modifiers_that_render_otherwise_than_the_viewport_are_said(blender):
    """The bake reads the viewport's meshes: a Subdivision at its default levels (viewport 1,
    render 2), or a modifier off in the viewport, renders what the bake does not see."""
    bpy = blender
    recv, occ = setup_scene(bpy, env=None)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert "not as it renders" not in bpy.context.scene.nbf.last_notes
    sub = occ[0].modifiers.new("Sub", 'SUBSURF')
    sub.levels, sub.render_levels = 1, 2
    arr = recv[0].modifiers.new("Arr", 'ARRAY')
    arr.show_viewport = False
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    notes = bpy.context.scene.nbf.last_notes
    assert "baked as the viewport shows it, not as it renders" in notes
    assert "Sub renders at level 2, the viewport's is 1" in notes and "Arr is on in renders and off" in notes
    # a source seen only through a collection instance, and Simplify's levels, are said too
    occ[0].modifiers.remove(sub)
    recv[0].modifiers.remove(arr)
    cube, _ = collection_instance(bpy, 0.2, (3.0, 3.0, 0.5))
    cube.modifiers.new("CubeSub", 'SUBSURF').render_levels = 3
    render = bpy.context.scene.render
    render.use_simplify, render.simplify_subdivision, render.simplify_subdivision_render = True, 0, 6
    for o in bpy.context.scene.objects:
        o.select_set(o == recv[0])
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    notes = bpy.context.scene.nbf.last_notes
    assert f"'{cube.name}': CubeSub renders at level 3" in notes
    assert "Simplify's Max Subdivision is 6 in renders and 0 in the viewport" in notes


def test_world_transforms_and_modifiers_are_evaluated(blender):
    bpy = blender
    recv, occ = setup_scene(bpy, env="forest")
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    before = pixels(bpy, "NBF_Plane").copy()
    # translating every object changes nothing under a distant environment: world matrices apply
    for o in bpy.context.scene.objects:
        o.location = (5.0, -3.0, 2.0)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    moved = pixels(bpy, "NBF_Plane")
    # only rays through the exact edges of the axis-aligned boxes may flip with float rounding
    assert np.abs(moved - before).sum() / before.sum() < 3e-3
    # an Array modifier on the pillar adds evaluated geometry, which then casts shadow
    pillar = bpy.data.objects["Pillar"]
    mod = pillar.modifiers.new("array", 'ARRAY')
    mod.count = 4
    mod.relative_offset_displace = (2.0, 0.0, 0.0)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    assert pixels(bpy, "NBF_Plane")[:, :3].sum() < before[:, :3].sum() * 0.995


def test_extreme_scene_scales_shade_the_same(blender):
    bpy = blender
    results = []
    for scale in (1.0, 1e-3, 1e4):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        setup_scene(bpy, scale=scale, env="city")
        bpy.context.scene.nbf.cache_dir = os.path.join(os.path.dirname(bpy.app.tempdir.rstrip("/")), f"s{scale}") + "/"
        assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
        assert bpy.ops.nbf.shade() == {'FINISHED'}
        results.append(pixels(bpy, "NBF_Plane")[:, :3].copy())
    for r in results[1:]:
        # only rays through the exact edges of the axis-aligned boxes may flip with float rounding
        assert np.abs(r - results[0]).sum() / results[0].sum() < 3e-3


def test_two_objects_get_their_own_textures_from_a_shared_material(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    second = recv[0].copy()
    second.data = recv[0].data.copy()
    second.location.x = 10.0
    bpy.context.scene.collection.objects.link(second)
    second.select_set(True)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    a, b = recv[0].material_slots[0].material, second.material_slots[0].material
    assert a != b
    assert a.node_tree.nodes["NBF Texture"].image.name == "NBF_Plane"
    assert b.node_tree.nodes["NBF Texture"].image.name == f"NBF_{second.name}"
    # the copy far away is unshadowed: brighter than the original plane
    assert pixels(bpy, f"NBF_{second.name}")[:, :3].sum() > pixels(bpy, "NBF_Plane")[:, :3].sum()


def test_zero_area_faces_are_skipped_with_a_warning(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    me = recv[0].data
    # collapse one extra triangle onto a point: no UV area, no 3D area
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(me)
    v = [bm.verts.new((0.1, 0.1, 0.0)) for _ in range(3)]
    bm.faces.new(v)
    bm.to_mesh(me)
    bm.free()
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.isfinite(pixels(bpy, "NBF_Plane")).all()


# ---------------------------------------------------------------- bad input
def test_a_selection_that_is_not_a_mesh(blender):
    bpy = blender
    setup_scene(bpy)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    for o in bpy.context.scene.objects:
        o.select_set(o == cam)
    with pytest.raises(RuntimeError, match="no mesh selected .*'Cam' \\(camera\\)"):
        bpy.ops.nbf.bake_transport()
    with pytest.raises(RuntimeError, match="no mesh selected"):
        bpy.ops.nbf.shade()


def test_a_mesh_without_uvs(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    recv[0].data.uv_layers.remove(recv[0].data.uv_layers[0])
    with pytest.raises(RuntimeError, match="'Plane' has no UV map"):
        bpy.ops.nbf.bake_transport()
    assert not recv[0].nbf.bake_file


def test_shading_before_baking(blender):
    bpy = blender
    setup_scene(bpy)
    with pytest.raises(RuntimeError, match="'Plane' has no bake: run Bake Transport"):
        bpy.ops.nbf.shade()
    assert "NBF_Plane" not in bpy.data.images


def test_shade_locks_the_interface_for_animation_renders_once(blender):
    bpy = blender
    setup_scene(bpy)
    sc = bpy.context.scene
    sc.render.use_lock_interface = False
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    # the frame-change re-shade of an animation render runs on the render thread
    assert sc.render.use_lock_interface and "Lock Interface turned on" in sc.nbf.last_notes
    assert bpy.ops.nbf.shade() == {'FINISHED'} and "Lock Interface" not in sc.nbf.last_notes  # said once


def test_no_environment_keeps_earlier_results(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    before = pixels(bpy, "NBF_Plane").copy()
    bake_file = bpy.path.abspath(recv[0].nbf.bake_file)
    stamp = os.path.getmtime(bake_file)
    bpy.context.scene.nbf.env_image = None
    with pytest.raises(RuntimeError, match="no environment image"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    assert os.path.getmtime(bake_file) == stamp


def test_bake_neural_basis_refuses_an_unreadable_environment_before_any_work(blender, tmp_path):
    bpy = blender
    recv, _ = setup_scene(bpy)
    junk = tmp_path / "sky.exr"
    junk.write_text("not an image")  # Blender loads images lazily: this one has no pixels
    bpy.context.scene.nbf.env_image = bpy.data.images.load(str(junk))
    with pytest.raises(RuntimeError, match="has no pixels"):
        bpy.ops.nbf.bake_neural_basis()
    assert not recv[0].nbf.bake_file and not recv[0].nbf.model_file  # nothing baked or trained first
    assert bpy.context.scene.nbf.method != 'NEURAL'


def test_nan_and_inf_in_the_environment_are_treated_as_black(blender):
    bpy = blender
    setup_scene(bpy, env=None)
    env = bpy.data.images.new("bad", 16, 8, float_buffer=True)
    px = np.ones((8, 16, 4), np.float32)
    px[2, 3, 0] = np.nan
    px[4, 5, :3] = np.inf
    env.pixels.foreach_set(px.ravel())
    bpy.context.scene.nbf.env_image = env
    bpy.ops.nbf.bake_transport()
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    out = pixels(bpy, "NBF_Plane")
    assert np.isfinite(out).all() and out[:, :3].max() > 0


def test_direction_res_not_a_multiple_of_four(blender):
    bpy = blender
    setup_scene(bpy)
    bpy.context.scene.nbf.direction_res = 10
    with pytest.raises(RuntimeError, match="not a multiple of 4"):
        bpy.ops.nbf.bake_transport()


def test_hidden_objects_do_not_occlude(blender):
    bpy = blender
    recv, occ = setup_scene(bpy)
    for o in occ:
        o.hide_render = True
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    px = pixels(bpy, "NBF_Plane")[:, :3]
    assert px.std(axis=0).max() < 1e-3 * px.mean()  # no shadows left: uniform plane


def glossy_half(bpy, plane, roughness=None):
    """A scene camera, and the plane's second triangle a GGX Glossy BSDF seen from it."""
    scene_camera(bpy)
    shiny = bpy.data.materials.new("shiny")
    shiny.use_nodes = True
    nt = shiny.node_tree
    nt.nodes.remove(nt.nodes["Principled BSDF"])
    node = nt.nodes.new("ShaderNodeBsdfGlossy")
    node.distribution = 'GGX'
    if roughness is not None:
        node.inputs["Roughness"].default_value = roughness
    nt.links.new(node.outputs["BSDF"], nt.nodes["Material Output"].inputs["Surface"])
    plane.data.materials.append(shiny)
    plane.data.polygons[1].material_index = 1
    return node


def _neural_setup(bpy, glossy=False):
    recv, occ = setup_scene(bpy, size=16, n=16)
    bpy.context.scene.nbf.train_epochs = 3
    if glossy:  # half the plane a GGX Glossy BSDF seen from a camera: the TPI path
        glossy_half(bpy, recv[0], roughness=0.5)
    return recv, occ


def _summary(bpy):
    import conftest

    common = conftest.extension_module().operators.common
    import json

    with open(os.path.join(common.cache_dir(bpy.context.scene), "summary.json")) as f:
        return json.load(f)


def test_bake_neural_basis_end_to_end_then_skips_everything(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    sc = bpy.context.scene
    assert sc.nbf.method == 'NEURAL'
    plane = recv[0]
    for prop in ("bake_file", "model_file", "latent_file"):
        assert os.path.isfile(bpy.path.abspath(getattr(plane.nbf, prop))), prop
    assert not plane.nbf.glossy_model_file  # a diffuse object: no BRDF slices, no glossy model, no TPI
    summary = _summary(bpy)
    assert summary["steps"]["bake"]["baked"] == ["Plane"] and len(summary["steps"]["train"]["trained"]) == 1
    assert summary["skipped"]["no_tpi"] == ["Plane"]
    assert (summary["sun_core"], summary["sun_visibility"], summary["light_rotation"]) == (16, "BITS", "RESAMPLE")
    neural_px = pixels(bpy, "NBF_Plane")[:, :3].copy()
    sc.nbf.method = 'REFERENCE'
    assert bpy.ops.nbf.shade() == {'FINISHED'} and "REFERENCE" in sc.nbf.last_report
    ref_px = pixels(bpy, "NBF_Plane")[:, :3]
    assert not np.array_equal(neural_px, ref_px)
    assert np.sqrt(np.mean((neural_px - ref_px) ** 2) / np.mean(ref_px ** 2)) < 0.05
    # a second click on the unchanged scene re-bakes, re-trains and re-encodes nothing
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert sc.nbf.last_report.startswith("Nothing changed")
    summary = _summary(bpy)
    assert summary["steps"]["bake"] == {"baked": [], "unchanged": ["Plane"], "new_materials_only": []}
    assert summary["steps"]["train"]["trained"] == [] and summary["steps"]["encode"]["encoded"] == []


def test_bake_neural_basis_glossy_trains_a_tpi_model_toward_the_camera(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy, glossy=True)
    bpy.context.scene.nbf.sun_shadows = 'CELLS'  # the Sun Core below integrates a sun left in the map
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    plane = recv[0]
    for prop in ("model_file", "latent_file", "glossy_model_file", "glossy_latent_file"):
        assert os.path.isfile(bpy.path.abspath(getattr(plane.nbf, prop))), prop
    sc = bpy.context.scene

    def rel(a, b):
        return np.sqrt(np.mean((a - b) ** 2) / np.mean(b ** 2))

    def shaded(method):
        sc.nbf.method = method
        assert bpy.ops.nbf.shade() == {'FINISHED'} and method in sc.nbf.last_report
        return pixels(bpy, "NBF_Plane")[:, :3].copy()

    neural_px, ref_px = shaded('NEURAL'), shaded('REFERENCE')
    assert not np.array_equal(neural_px, ref_px) and rel(neural_px, ref_px) < 0.05
    # the Sun Core reaches the glossy texels too: with every direction in it, NEURAL is the exact
    # TPI there and the exact DPI on the diffuse half, to float32 rounding (2.5e-7 measured; 4.4e-6
    # with the glossy texels left at the default 16)
    sc.nbf.sun_core = 256
    assert rel(shaded('NEURAL'), ref_px) < 1e-6 < rel(neural_px, ref_px)
    sc.nbf.sun_core = 16
    # and so does its Sun Visibility: read off the decoded latents, near the exact result too
    import conftest

    sc.nbf.sun_visibility = 'DECODED'
    assert rel(shaded('NEURAL'), ref_px) < 0.05
    glossy = [entry[1].shader for entry in conftest.extension_module().operators.shade._GLOSSY.values()]
    assert glossy and all(terms.sun_visibility == 'DECODED' and terms.floats_used == 193 for terms in glossy)
    sc.nbf.sun_visibility = 'BITS'
    # moving the camera: NEURAL re-encodes the glossy rows toward the new view with the same model
    sc.camera.location = (1.0, -4.0, 3.5)
    bpy.context.view_layer.update()
    moved_neural, moved_ref = shaded('NEURAL'), shaded('REFERENCE')
    assert not np.allclose(moved_ref, ref_px)  # the highlights moved
    assert rel(moved_neural, moved_ref) < 0.05
    # the panel's Lobe Core is the fit's default; changing it re-trains the glossy model only
    from nbf_addon import neural

    assert sc.nbf.glossy_core == neural.FitConfig().glossy_core
    assert neural.SceneModel.load(bpy.path.abspath(plane.nbf.glossy_model_file)).core == sc.nbf.glossy_core
    diffuse = os.stat(bpy.path.abspath(plane.nbf.model_file)).st_mtime_ns
    sc.nbf.glossy_core = 0
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert neural.SceneModel.load(bpy.path.abspath(plane.nbf.glossy_model_file)).core == 0
    assert os.stat(bpy.path.abspath(plane.nbf.model_file)).st_mtime_ns == diffuse
    assert rel(shaded('NEURAL'), moved_ref) < 0.05


def test_neural_terms_a_worker_builds_after_a_file_load_are_not_kept(blender):
    """A worker thread building a shader's cached terms when a file loads (or the extension is
    disabled) must not put them back in the cache that the load emptied."""
    import conftest

    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    ops = conftest.extension_module().operators
    bake = ops.shade.bake_of(recv[0])[1]
    ops.shade._NEURAL.clear()
    build = ops.shade._texel_terms_plan(recv[0], "diffuse", bake)  # read on the UI thread
    ops.live._GENERATION[0] += 1  # a file loaded while the worker ran
    assert build(bake) is not None and ops.shade._NEURAL == {}
    assert ops.shade._texel_terms_plan(recv[0], "diffuse", bake)(bake) is not None
    assert list(ops.shade._NEURAL) == [(recv[0].name, "diffuse")]


def test_a_camera_moved_after_training_still_encodes_and_shades(blender):
    """Bake Neural Basis trains for minutes while the user works on: a camera moved meanwhile (or
    before Encode) keeps the glossy model valid. Its latents are encoded toward the view it was
    trained for, and Shade re-encodes toward the new one."""
    from nbf_addon import neural

    bpy = blender
    recv, _ = _neural_setup(bpy, glossy=True)
    sc = bpy.context.scene
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.train() == {'FINISHED'}
    sc.camera.location = (1.0, -4.0, 3.5)
    bpy.context.view_layer.update()
    assert bpy.ops.nbf.encode() == {'FINISHED'}
    plane = recv[0]
    model = neural.SceneModel.load(bpy.path.abspath(plane.nbf.glossy_model_file))
    assert neural.stored_latent_key(bpy.path.abspath(plane.nbf.glossy_latent_file)) == (model.hash, model.source_hash)
    sc.nbf.method = 'REFERENCE'
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    reference = pixels(bpy, "NBF_Plane")[:, :3].copy()
    sc.nbf.method = 'NEURAL'
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    neural_px = pixels(bpy, "NBF_Plane")[:, :3]
    assert np.sqrt(np.mean((neural_px - reference) ** 2) / np.mean(reference ** 2)) < 0.05


def test_neural_shade_refuses_latents_of_another_model(blender):
    bpy = blender
    _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    bpy.context.scene.nbf.train_epochs = 4  # another fit: another model, the latents not re-encoded
    assert bpy.ops.nbf.train() == {'FINISHED'}
    with pytest.raises(RuntimeError, match="encoded by another model"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)  # the earlier result is intact
    assert bpy.ops.nbf.encode() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    # a truncated latent texture: a one-line error, the texture as it was
    shaded = pixels(bpy, "NBF_Plane").copy()
    latents = bpy.path.abspath(bpy.data.objects["Plane"].nbf.latent_file)
    with open(latents, "rb") as f:
        head = f.read(300)
    with open(latents, "wb") as f:
        f.write(head)
    with pytest.raises(RuntimeError, match="cannot read"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), shaded)


def test_neural_steps_explain_what_is_missing(blender):
    bpy = blender
    _neural_setup(bpy)
    with pytest.raises(RuntimeError, match="run Bake Transport"):
        bpy.ops.nbf.train()
    bpy.context.scene.nbf.method = 'NEURAL'
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    with pytest.raises(RuntimeError, match="run Train"):
        bpy.ops.nbf.encode()
    with pytest.raises(RuntimeError, match="no diffuse neural model"):
        bpy.ops.nbf.shade()


def test_training_worker_cancels_keeping_a_checkpoint_and_resumes(blender, tmp_path):
    import conftest

    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ops = conftest.extension_module().operators
    from nbf_addon import neural

    Cancelled = ops.neural.Cancelled  # the extension's own class (it imports nbf_addon as a subpackage)
    bake_path = bpy.path.abspath(recv[0].nbf.bake_file)
    out = str(tmp_path / "m.safetensors")
    config = neural.FitConfig(epochs=400, checkpoint_every=1)
    import time

    def wait_for(condition, seconds=120):
        end = time.monotonic() + seconds
        while not condition():
            assert time.monotonic() < end and worker.running, worker.stderr
            time.sleep(0.05)

    worker = ops.neural.Worker(bake_path, "diffuse", None, out, config)
    wait_for(lambda: worker.poll() >= 0.01)  # the first epochs have run
    worker.cancel()
    with pytest.raises(Cancelled, match="resumes"):
        worker.finished()
    assert os.path.isfile(out + ".checkpoint") and not os.path.exists(out)
    assert not os.path.exists(worker.cancel_file)
    stopped = worker.last["epoch"]
    worker = ops.neural.Worker(bake_path, "diffuse", None, out, config)
    wait_for(lambda: worker.poll() > 0)
    assert worker.seen[0]["epoch"] == stopped + 1  # resumed after the last whole epoch, not restarted
    worker.cancel()
    with pytest.raises(Cancelled):
        worker.finished()


# ---------------------------------------------------------------- the modal (interactive) runs
class _WindowManager:
    """Stands in for the window manager of a UI session: timers, the modal handler, the progress bar."""

    def __init__(self):
        self.timers, self.handlers, self.progress, self.open_bars = [], [], [], 0

    def event_timer_add(self, step, window=None):
        self.timers.append(object())
        return self.timers[-1]

    def event_timer_remove(self, timer):
        self.timers.remove(timer)

    def modal_handler_add(self, op):
        self.handlers.append(op)

    def progress_begin(self, low, high):
        self.open_bars += 1

    def progress_update(self, value):
        self.progress.append(value)

    def progress_end(self):
        self.open_bars -= 1


class _UIContext:
    """bpy.context with a window manager and no screen: what a modal operator sees in the UI."""

    def __init__(self, bpy):
        self._bpy, self.window_manager, self.window, self.screen = bpy, _WindowManager(), None, None

    def __getattr__(self, name):
        return getattr(self._bpy.context, name)


def _modal_instance(op_class, base=None):
    """The operator's own methods on a plain object, so its modal() can be driven tick by tick
    (background Blender has no event loop: invoke() runs execute() there)."""
    import conftest

    base = base or conftest.extension_module().operators.neural._Modal
    methods = {k: v for k, v in vars(op_class).items() if callable(v) and not k.startswith("__")}
    reports = []
    methods.update(bl_label=op_class.bl_label, reports=reports,
                   report=lambda self, kind, message: reports.append((set(kind), message)))
    return type("Driven" + op_class.__name__, (base,), methods)()


def _event(kind, ctrl=False):
    import types

    return types.SimpleNamespace(type=kind, ctrl=ctrl, oskey=False)


def _tick(op, ctx, until, seconds=180):
    """TIMER events until `until(result)`; the last result."""
    import time

    end = time.monotonic() + seconds
    while True:
        result = op.modal(ctx, _event('TIMER'))
        if until(result):
            return result
        assert result == {'RUNNING_MODAL'} and time.monotonic() < end, (result, op.reports)
        time.sleep(0.02)


def _assert_released(bpy, ctx):
    assert ctx.window_manager.timers == [] and ctx.window_manager.open_bars == 0
    assert bpy.context.scene.nbf.busy == ""


def test_without_torch_training_is_refused_before_the_bake_and_the_worker(blender, monkeypatch):
    import conftest

    bpy = blender
    preferences = conftest.extension_module().panels.preferences
    recv, _ = _neural_setup(bpy)
    monkeypatch.setattr(preferences, "available", lambda module: module != "torch")
    with pytest.raises(RuntimeError, match="torch missing.*Install Missing Modules"):
        bpy.ops.nbf.bake_neural_basis()
    assert not recv[0].nbf.bake_file  # refused before the bake, not after it
    assert bpy.context.scene.nbf.busy == ""
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # baking needs no torch
    with pytest.raises(RuntimeError, match="torch missing"):
        bpy.ops.nbf.train()
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op.guarded(op._begin, ctx) == {'CANCELLED'} and getattr(op, "_worker", None) is None
    _assert_released(bpy, ctx)


def test_modal_train_runs_to_the_end_with_progress(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    assert ctx.window_manager.handlers == [op] and len(ctx.window_manager.timers) == 1
    assert "Esc" in bpy.context.scene.nbf.busy
    assert bpy.types.NBF_OT_train.poll(bpy.context) is False  # one NBF job at a time
    # an event other than the timer passes through; Ctrl+Z is swallowed (no undo under a job)
    assert op.modal(ctx, _event('MOUSEMOVE')) == {'PASS_THROUGH'}
    assert op.modal(ctx, _event('Z', ctrl=True)) == {'RUNNING_MODAL'}
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}
    progress = ctx.window_manager.progress
    assert progress and progress == sorted(progress) and 0 <= progress[0] and progress[-1] <= 1
    assert op.reports[-1][0] == {'INFO'} and op.reports[-1][1].startswith("Trained 1")
    assert os.path.isfile(bpy.path.abspath(recv[0].nbf.model_file))
    _assert_released(bpy, ctx)


def test_an_undo_from_the_menu_under_a_running_job_keeps_its_busy_line(blender):
    bpy = blender
    _neural_setup(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    bpy.ops.ed.undo_push(message="baked")
    bpy.context.scene.nbf.train_epochs = 4
    bpy.ops.ed.undo_push(message="epochs")
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    busy = bpy.context.scene.nbf.busy
    assert busy.startswith("Training")
    # Edit > Undo: a menu click passes through the modal (only its Ctrl+Z is swallowed). The undo
    # restores the settings of before the run, its Busy line among them (none)
    bpy.ops.ed.undo()
    scene = bpy.context.scene
    assert scene.nbf.train_epochs == 3  # the settings are the undo's
    assert scene.nbf.busy == busy and bpy.types.NBF_OT_train.poll(bpy.context) is False  # the job's line
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert os.path.isfile(bpy.path.abspath(bpy.data.objects["Plane"].nbf.model_file))
    _assert_released(bpy, ctx)
    # an undo step pushed while a job ran holds its Busy line: undone to after the job ended, it
    # would refuse every NBF job until the file is reloaded
    bpy.context.scene.nbf.busy, bpy.context.scene.nbf.progress = "Training (Esc to cancel)", 0.4
    bpy.ops.ed.undo_push(message="moved during the job")
    bpy.ops.ed.undo_push(message="later")
    bpy.ops.ed.undo()
    assert bpy.context.scene.nbf.busy == "" and bpy.context.scene.nbf.progress == 0.0
    assert bpy.types.NBF_OT_train.poll(bpy.context)


def test_a_modal_train_finishes_in_its_own_scene_after_a_scene_switch(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    first = bpy.context.scene
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    ctx.scene = bpy.data.scenes.new("Other")  # no objects, other settings
    ctx.scene.nbf.train_epochs = 1
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert first.nbf.busy == "" and ctx.scene.nbf.busy == "" and op.reports[-1][1].startswith("Trained 1")
    assert os.path.isfile(bpy.path.abspath(recv[0].nbf.model_file))
    assert "Trained 1" in first.nbf.last_report and not ctx.scene.nbf.last_report


@pytest.mark.parametrize("job", ["train", "bake_transport"])
def test_disabling_the_extension_under_a_running_job_releases_it(blender, job):
    import conftest

    bpy = blender
    ext = conftest.extension_module()
    if job == "train":
        _neural_setup(bpy)
        assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
        ctx = _UIContext(bpy)
        op = _modal_instance(bpy.types.NBF_OT_train)
        assert op._begin(ctx) == {'RUNNING_MODAL'}
        op.modal(ctx, _event('TIMER'))  # its worker started
    else:
        op, ctx = _two_object_transport_bake(bpy)
    assert bpy.context.scene.nbf.busy
    ext.unregister()  # Blender frees the modal operator without calling its cancel()
    ext.register()
    assert bpy.context.scene.nbf.busy == "" and bpy.context.scene.nbf.progress == 0.0
    assert ctx.window_manager.timers == [] and ctx.window_manager.open_bars == 0
    assert getattr(op, "_worker", None) is None and bpy.types.NBF_OT_train.poll(bpy.context)


def test_modal_train_esc_stops_the_worker_keeps_a_checkpoint_and_train_resumes(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    sc = bpy.context.scene
    sc.nbf.train_epochs = 400
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    _tick(op, ctx, lambda r: op._worker is not None and op._worker.seen)  # the first epoch has run
    worker = op._worker
    states = [op.modal(ctx, _event('ESC'))]
    if worker.running:  # stopping: the viewport's own events pass through meanwhile
        assert op.modal(ctx, _event('MOUSEMOVE')) == {'PASS_THROUGH'}
        assert op.modal(ctx, _event('ESC')) == {'RUNNING_MODAL'}  # a second Esc is the job's
    states += [_tick(op, ctx, lambda r: r != {'RUNNING_MODAL'} or worker.running)]
    if worker.running:  # still stopping: the UI stays responsive, the panel says so
        assert "Cancelling" in sc.nbf.busy
        states.append(_tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}))
    assert states[-1] == {'CANCELLED'} and not worker.running
    assert op.reports[-1][0] == {'WARNING'} and "resumes" in op.reports[-1][1]
    _assert_released(bpy, ctx)
    out = op._todo[0][4]
    assert os.path.isfile(out + ".checkpoint") and not os.path.exists(out)
    assert not recv[0].nbf.model_file
    sc.nbf.train_epochs = 400
    assert bpy.ops.nbf.train() == {'FINISHED'}  # resumes from the checkpoint and finishes
    assert os.path.isfile(out)


def test_modal_train_dropped_by_blender_stops_its_worker(blender):
    bpy = blender
    _neural_setup(bpy)
    bpy.context.scene.nbf.train_epochs = 400
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    op._begin(ctx)
    _tick(op, ctx, lambda r: op._worker is not None)
    worker = op._worker
    op.cancel(ctx)  # what Blender calls when it drops a modal operator (a file load, quitting)
    assert not worker.running
    _assert_released(bpy, ctx)


def test_a_file_saved_to_a_new_folder_during_training_keeps_the_model_beside_it(blender, tmp_path, monkeypatch):
    """The worker writes into the cache folder of the time the run began: a first save (or Save
    As) meanwhile moves the cache beside the new .blend, and the model follows it there, so the next
    run finds it and trains nothing."""
    bpy = blender
    recv, _ = _neural_setup(bpy)
    # relative, as the default: an unsaved file's cache is then in the system's temporary folder,
    # here one of this test's own
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    bpy.context.scene.nbf.cache_dir = f"//{tmp_path.name}/"
    assert not bpy.data.filepath and bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))  # while the worker trains
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    model = bpy.path.abspath(recv[0].nbf.model_file)
    assert os.path.dirname(model) == str(tmp_path / tmp_path.name) and os.path.isfile(model)
    assert bpy.ops.nbf.train() == {'FINISHED'}
    assert "unchanged" in bpy.context.scene.nbf.last_report, bpy.context.scene.nbf.last_report


def test_a_dropped_modal_train_stops_the_worker_even_when_its_cancel_file_cannot_be_written(blender, tmp_path):
    bpy = blender
    _neural_setup(bpy)
    bpy.context.scene.nbf.train_epochs = 2000  # long enough to be running at the Esc
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_train)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    op.modal(ctx, _event('TIMER'))
    worker = op._worker
    worker.cancel_file = str(tmp_path / "gone" / "cancel")  # the cache folder removed meanwhile
    op.cancel(ctx)  # Blender drops the modal (a file load, quitting)
    assert worker.proc.poll() is not None  # stopped, not left running
    _assert_released(bpy, ctx)


def test_modal_bake_neural_basis_runs_every_stage(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_neural_basis)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    stages = []
    _tick(op, ctx, lambda r: stages.append(op._stage) or r != {'RUNNING_MODAL'})
    assert [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s] == ["bake", "train", "finish"]
    assert op.reports[-1][0] == {'INFO'} and "trained 1" in op.reports[-1][1]
    progress = ctx.window_manager.progress
    assert progress == sorted(progress) and progress[-1] <= 1
    for prop in ("bake_file", "model_file", "latent_file"):
        assert os.path.isfile(bpy.path.abspath(getattr(recv[0].nbf, prop))), prop
    assert bpy.data.images.get("NBF_Plane") is not None
    _assert_released(bpy, ctx)


@pytest.mark.parametrize("job", ["train", "bake_neural_basis"])
def test_an_object_renamed_during_training_gets_its_model_under_its_new_name(blender, job):
    """F2 while the worker trains: the run follows the object (its session_uid) and finishes;
    before, it failed with "deleted or renamed during training" and the next run trained again."""
    bpy = blender
    recv, _ = _neural_setup(bpy)
    if job == "train":
        assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ctx = _UIContext(bpy)
    op = _modal_instance(getattr(bpy.types, f"NBF_OT_{job}"))
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    _tick(op, ctx, lambda r: getattr(op, "_worker", None) is not None)  # training has started
    recv[0].name = "Ground"
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    ground = bpy.data.objects["Ground"]
    model = bpy.path.abspath(ground.nbf.model_file)
    assert os.path.basename(model).startswith("Ground.") and os.path.isfile(model)
    if job == "bake_neural_basis":  # encoded and shaded under its new name too
        assert os.path.isfile(bpy.path.abspath(ground.nbf.latent_file)) and "NBF_Ground" in bpy.data.images
    _assert_released(bpy, ctx)
    assert bpy.ops.nbf.train() == {'FINISHED'} and "unchanged" in bpy.context.scene.nbf.last_report


def test_modal_bake_neural_basis_finishes_in_its_own_scene_and_view_layer(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    first = bpy.context.scene
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_neural_basis)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    other = bpy.data.scenes.new("Other")  # shown in the window from here on: its view layer and depsgraph
    ctx.scene, ctx.view_layer = other, other.view_layers[0]
    ctx.evaluated_depsgraph_get = lambda: other.view_layers[0].depsgraph
    assert not bpy.types.NBF_OT_train.poll(ctx)  # no second job, in the other scene either
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert first.nbf.busy == "" and other.nbf.busy == "" and not other.nbf.last_report
    # the objects' state read in their own view layer: nothing reads as changed since its bake
    assert "changed since it was baked" not in first.nbf.last_notes, first.nbf.last_notes
    assert os.path.isfile(bpy.path.abspath(recv[0].nbf.latent_file))
    assert bpy.types.NBF_OT_train.poll(ctx)


def test_blocking_bake_neural_basis_progress_runs_once_over_all_objects(blender):
    bpy = blender
    import blender_scene

    _neural_setup(bpy)
    second = blender_scene.mesh_object(scenes.default_scene()[0][0])
    second.location.z = -2.0
    second.select_set(True)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_neural_basis)
    setup = type(op)._setup

    def small_steps(context):  # several bake steps an object, so each reports progress more than once
        setup(op, context)
        for _, job in op._jobs:
            job.chunk_texels = 40

    op._setup = small_steps
    assert op._execute(ctx) == {'FINISHED'}, op.reports
    bar = ctx.window_manager.progress
    assert len(bar) >= 4
    assert bar and all(b >= a for a, b in zip(bar, bar[1:])) and bar[-1] <= 1.0  # never runs back
    assert ctx.window_manager.open_bars == 0


def test_modal_bake_neural_basis_esc_while_baking_keeps_the_finished_bakes(blender):
    bpy = blender
    import blender_scene

    recv, _ = _neural_setup(bpy)
    second = blender_scene.mesh_object(scenes.default_scene()[0][0])  # two objects to bake
    second.location.z = -2.0
    second.select_set(True)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_neural_basis)
    assert op._begin(ctx) == {'RUNNING_MODAL'} and len(op._jobs) == 2, op.reports
    bpy.ops.ed.undo_push(message="before the run")
    _tick(op, ctx, lambda r: op._bake_index == 1)
    first, second = (bpy.data.objects[o.name] for o, _ in op._jobs)
    assert op.modal(ctx, _event('ESC')) == {'CANCELLED'}
    assert op.reports[-1][0] == {'WARNING'} and "finished steps are kept" in op.reports[-1][1]
    assert os.path.isfile(bpy.path.abspath(first.nbf.bake_file)) and not second.nbf.bake_file
    assert not first.nbf.model_file
    _assert_released(bpy, ctx)
    name, kept = first.name, first.nbf.bake_file
    bpy.ops.ed.undo()  # the kept bake is an undo step of its own
    assert not bpy.data.objects[name].nbf.bake_file
    bpy.ops.ed.redo()
    assert bpy.data.objects[name].nbf.bake_file == kept


def test_modal_bake_neural_basis_goes_on_without_an_object_deleted_while_baking(blender):
    bpy = blender
    import blender_scene

    recv, _ = _neural_setup(bpy)
    second = blender_scene.mesh_object(scenes.default_scene()[0][0])
    second.location.z = -2.0
    second.select_set(True)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_neural_basis)
    assert op._begin(ctx) == {'RUNNING_MODAL'} and len(op._jobs) == 2, op.reports
    _tick(op, ctx, lambda r: op._bake_index == 1)
    first, kept = (o.name for o, _ in op._jobs)
    bpy.data.objects.remove(bpy.data.objects[first])
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert os.path.isfile(bpy.path.abspath(bpy.data.objects[kept].nbf.model_file))
    assert _summary(bpy)["steps"]["bake"]["baked"] == [kept] and _summary(bpy)["objects"] == [kept]
    assert "left out, deleted during the bake: " + first in bpy.context.scene.nbf.last_notes
    _assert_released(bpy, ctx)


def test_modal_bake_neural_basis_goes_on_without_an_unchanged_object_deleted_while_baking(blender):
    bpy = blender
    import blender_scene

    recv, _ = _neural_setup(bpy)
    second = blender_scene.mesh_object(scenes.default_scene()[0][0])
    second.location.z = -2.0
    recv[0].select_set(False)
    second.select_set(True)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # the second is baked: unchanged in the run below
    recv[0].select_set(True)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_neural_basis)
    assert op._begin(ctx) == {'RUNNING_MODAL'} and [o.name for o, _ in op._jobs] == [recv[0].name], op.reports
    op.modal(ctx, _event('TIMER'))
    plane, kept = second.name, recv[0].name
    bpy.data.objects.remove(second)  # the unchanged one, deleted while the other bakes
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert _summary(bpy)["objects"] == [kept] and _summary(bpy)["steps"]["bake"]["unchanged"] == []
    assert "left out, deleted during the bake: " + plane in bpy.context.scene.nbf.last_notes
    _assert_released(bpy, ctx)


# ---------------------------------------------------------------- UI and registration
class RecordingLayout:
    """Stands in for bpy's UILayout: records every call, returns itself for sub-layouts."""

    def __init__(self, calls=None):
        self.calls = [] if calls is None else calls

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            return RecordingLayout(self.calls)

        return call


def test_panel_and_preferences_draw(blender):
    bpy = blender
    setup_scene(bpy)
    bpy.context.scene.nbf.last_report = "Baked 1 object; 0 uncovered texels skipped"
    bpy.context.scene.nbf.busy = "Baking"
    bpy.context.scene.nbf.last_notes = "first warning; second warning"
    panel_cls = bpy.types.NBF_PT_main
    assert panel_cls.bl_space_type == 'VIEW_3D' and panel_cls.bl_category == "NBF"
    fake = type("P", (), {"layout": RecordingLayout()})()
    panel_cls.draw(fake, bpy.context)
    ops = [a[0] for n, a, k in fake.layout.calls if n == "operator"]
    assert {"nbf.bake_neural_basis", "nbf.bake_transport", "nbf.train", "nbf.encode", "nbf.shade"} <= set(ops)
    props = [a[1] for n, a, k in fake.layout.calls if n == "prop"]
    assert {"rotation", "method", "texture_size", "direction_res", "progress", "follow_camera"} <= set(props)
    assert "light_rotation" not in props and "sun_core" not in props  # REFERENCE: exact, whatever the light
    bpy.context.scene.nbf.method = 'NEURAL'
    assert "sun_shadows" in props  # every method's sun
    fake_neural = type("P", (), {"layout": RecordingLayout()})()
    panel_cls.draw(fake_neural, bpy.context)
    drawn = {a[1] for n, a, k in fake_neural.layout.calls if n == "prop"}
    assert "light_rotation" in drawn and "sun_core" not in drawn  # a traced sun leaves no Sun Core
    bpy.context.scene.nbf.sun_shadows = 'CELLS'
    fake_neural = type("P", (), {"layout": RecordingLayout()})()
    panel_cls.draw(fake_neural, bpy.context)
    assert {"light_rotation", "sun_core", "sun_visibility"} <= {a[1] for n, a, k in fake_neural.layout.calls
                                                                if n == "prop"}
    bpy.context.scene.nbf.sun_core = 0  # no sun core: nothing to read its visibility from
    fake_neural = type("P", (), {"layout": RecordingLayout()})()
    panel_cls.draw(fake_neural, bpy.context)
    assert "sun_visibility" not in {a[1] for n, a, k in fake_neural.layout.calls if n == "prop"}
    bpy.context.scene.nbf.sun_core = 16
    warned = [k.get("text") for n, a, k in fake.layout.calls if n == "label" and k.get("icon") == 'ERROR']
    assert warned == ["first warning", "second warning"]
    prefs = next(c for c in bpy.types.AddonPreferences.__subclasses__() if c.__name__ == "NBF_AddonPreferences")
    fake = type("P", (), {"layout": RecordingLayout()})()
    prefs.draw(fake, bpy.context)
    labels = [k.get("text", "") for n, a, k in fake.layout.calls if n == "label"]
    assert any(t.startswith("embreex: found") for t in labels)
    assert any(t.startswith("torch: ") for t in labels)


def test_warnings_and_errors_stay_in_the_panel(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.context.scene.render.use_lock_interface = True  # else the first Shade notes turning it on
    glossy_half(bpy, recv[0], roughness=0.0)  # below the direction maps' reach: a warning
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert "shaded as" in bpy.context.scene.nbf.last_notes
    bpy.context.scene.camera = None
    with pytest.raises(RuntimeError, match="add a scene camera"):
        bpy.ops.nbf.shade()
    assert bpy.context.scene.nbf.last_notes.startswith("Shade: ") and "add a scene camera" in \
        bpy.context.scene.nbf.last_notes
    scene_camera(bpy)
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # a clean run clears them
    assert bpy.context.scene.nbf.last_notes == ""


def test_the_module_installer_pins_what_requirements_txt_pins(blender):
    import conftest

    prefs = conftest.extension_module().panels.preferences
    root = os.path.join(os.path.dirname(__file__), "..")
    with open(os.path.join(root, "requirements.txt")) as f:
        pins = dict(line.strip().split("==") for line in f if "==" in line and not line.startswith("#"))
    for requirement in prefs.DEPENDENCIES.values():
        name, version = requirement.split("==")
        assert pins[name] == version, requirement


def test_the_module_install_runs_pip_without_its_version_check(blender):
    import conftest

    command = conftest.extension_module().panels.preferences.pip_command(["torch==2.15.0"])
    assert command[1:4] == ["-m", "pip", "install"] and "--disable-pip-version-check" in command
    assert command[-1] == "torch==2.15.0"


def _fake_pip(monkeypatch, prefs, code: str):
    import sys

    import tempfile

    monkeypatch.setattr(prefs, "pip_command", lambda missing: [sys.executable, "-c", code])
    monkeypatch.setattr(prefs, "available", lambda module: module != "torch")  # one missing module
    folder = tempfile.mkdtemp(prefix="nbf-site-")  # its marks of an unfinished install go here
    monkeypatch.setattr(prefs, "site_packages", lambda: folder)


def test_a_module_an_install_left_half_written_reads_as_missing(blender, monkeypatch, tmp_path):
    """Esc during pip (or its failure) may leave part of a module in the extension's folder, which
    find_spec finds: it reads as missing, so Install Missing Modules can finish it. (A module of its
    own, as torch may be imported in this process already, where find_spec reads sys.modules.)"""
    import importlib
    import sys

    import conftest

    bpy = blender
    prefs = conftest.extension_module().panels.preferences
    folder = tmp_path / "site-packages"
    folder.mkdir()
    monkeypatch.setattr(prefs, "site_packages", lambda: str(folder))
    monkeypatch.setattr(prefs, "DEPENDENCIES", {"embreex": prefs.DEPENDENCIES["embreex"],
                                                "nbf_half_written": "nbf_half_written==1.0"})
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setattr(prefs, "pip_command",
                        lambda missing: [sys.executable, "-c", "import time; print('Installing', flush=True); "
                                                               "time.sleep(60)"])
    assert not prefs.available("nbf_half_written")
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_install_dependencies, base=object)
    assert op._begin(ctx) == {'RUNNING_MODAL'} and op._missing_reqs == ["nbf_half_written==1.0"]
    assert op.modal(ctx, _event('ESC')) == {'CANCELLED'}
    (folder / "nbf_half_written").mkdir()
    (folder / "nbf_half_written" / "__init__.py").write_text("")  # what pip wrote before it was stopped
    importlib.invalidate_caches()
    assert prefs.incomplete() == {"nbf_half_written"}
    assert not prefs.available("nbf_half_written") and prefs.available("embreex")  # the others as they were
    assert op._missing() == ["nbf_half_written==1.0"]  # so the button is there to finish it
    monkeypatch.setattr(prefs, "pip_command", lambda missing: [sys.executable, "-c", "print('Installed')"])
    op = _modal_instance(bpy.types.NBF_OT_install_dependencies, base=object)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}, seconds=30) == {'FINISHED'}
    assert prefs.incomplete() == set() and prefs.available("nbf_half_written")


def test_modal_module_install_shows_pip_lines_and_finishes(blender, monkeypatch):
    import conftest

    bpy = blender
    prefs = conftest.extension_module().panels.preferences
    _fake_pip(monkeypatch, prefs, "import time; print('Collecting torch', flush=True); time.sleep(0.3); "
                                  "print('Successfully installed torch')")
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_install_dependencies, base=object)
    assert op._begin(ctx) == {'RUNNING_MODAL'} and op._missing_reqs == ["torch==2.15.0"]
    assert ctx.window_manager.handlers == [op] and len(ctx.window_manager.timers) == 1
    result = _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}, seconds=30)
    assert result == {'FINISHED'} and op.reports[-1][0] == {'INFO'} and "Installed torch==2.15.0" in op.reports[-1][1]
    assert op._lines == ["Collecting torch", "Successfully installed torch"]
    assert ctx.window_manager.timers == [] and prefs.STATUS["line"] == ""


def test_modal_module_install_reports_a_pip_failure_and_esc_stops_pip(blender, monkeypatch):
    import conftest

    bpy = blender
    prefs = conftest.extension_module().panels.preferences
    # pip's reason, not the notice pip prints after it
    _fake_pip(monkeypatch, prefs, "import sys; print('ERROR: No matching distribution found for torch'); "
                                  "print('', file=sys.stderr); print('[notice] To update, run: pip install --upgrade pip', "
                                  "file=sys.stderr); sys.exit(1)")
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_install_dependencies, base=object)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}, seconds=30) == {'CANCELLED'}
    assert op.reports[-1] == ({'ERROR'}, "pip failed: ERROR: No matching distribution found for torch")
    _fake_pip(monkeypatch, prefs, "import time; print('Downloading', flush=True); time.sleep(60)")
    op = _modal_instance(bpy.types.NBF_OT_install_dependencies, base=object)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    assert op.modal(ctx, _event('ESC')) == {'CANCELLED'}
    assert op._proc.poll() is not None and ctx.window_manager.timers == []
    assert op.reports[-1][0] == {'WARNING'} and "Install cancelled" in op.reports[-1][1]


def test_a_module_install_holds_nbf_jobs_and_disabling_the_extension_stops_it(blender, monkeypatch):
    import conftest

    bpy = blender
    ext = conftest.extension_module()
    prefs = ext.panels.preferences
    _neural_setup(bpy)
    _fake_pip(monkeypatch, prefs, "import time; print('Downloading', flush=True); time.sleep(60)")
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_install_dependencies, base=object)
    assert bpy.types.NBF_OT_train.poll(bpy.context)
    assert op._begin(ctx) == {'RUNNING_MODAL'}
    # a training worker must not import the modules pip is writing, nor a second pip start
    assert not bpy.types.NBF_OT_train.poll(bpy.context)
    assert not bpy.types.NBF_OT_bake_neural_basis.poll(bpy.context)
    assert not bpy.types.NBF_OT_install_dependencies.poll(bpy.context)
    ext.unregister()  # Blender frees the modal operator without calling its cancel()
    ext.register()
    assert op._proc.poll() is not None, "pip outlived the extension"
    assert ctx.window_manager.timers == [] and prefs.STATUS["line"] == ""
    assert not ext.operators.common.RUNNING and bpy.types.NBF_OT_train.poll(bpy.context)


def test_register_unregister_ten_times(blender):
    import conftest

    bpy = blender
    ext = conftest.extension_module()
    for _ in range(10):
        ext.unregister()
        assert not hasattr(bpy.types.Scene, "nbf") and not hasattr(bpy.types, "NBF_OT_bake_transport")
        ext.register()
        ext.register()  # a second register is harmless
    assert hasattr(bpy.types.Scene, "nbf") and bpy.ops.nbf.bake_transport.poll() in (True, False)


def test_batch_script_writes_an_object_with_a_slash_in_its_name_inside_the_output_folder(blender, tmp_path):
    import importlib.util

    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    spec = importlib.util.spec_from_file_location("nbf_batch", os.path.join(os.path.dirname(__file__), "..",
                                                                            "scripts", "nbf_batch.py"))
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    recv[0].name = "a/../../x"  # Blender allows it
    name = recv[0].name
    out = tmp_path / "deep" / "out"
    assert batch.run(["--objects", name, "--env", "studio", "--out", str(out), "--method", "PCA",
                      "--budget", "24", "--texture-size", "12"]) == 0
    written = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.exr"))
    assert written == ["deep/out/" + batch.output_name(name)] and "/" not in batch.output_name(name)
    with open(out / "summary.json") as f:
        assert json.load(f)["files"] == {name: batch.output_name(name)}
    assert batch.output_name("a_.._.._x") != batch.output_name(name)  # names that differ keep their own files


def test_batch_script_bakes_shades_and_reports_bad_input(blender, tmp_path, capsys):
    import importlib.util

    bpy = blender
    setup_scene(bpy, env=None)
    spec = importlib.util.spec_from_file_location("nbf_batch", os.path.join(os.path.dirname(__file__), "..",
                                                                            "scripts", "nbf_batch.py"))
    batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(batch)
    out = tmp_path / "out"
    env = envmap.bundled_hdri("studio")
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--texture-size", "8",
                      "--direction-res", "8", "--epochs", "2"]) == 0
    assert (out / "NBF_Plane.exr").stat().st_size > 0
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "NEURAL" and summary["bake_neural_basis"]["steps"]["bake"]["baked"] == ["Plane"]
    assert summary["light_rotation"] == "RESAMPLE" and summary["sun_core"] == 16
    exact = envmap.read_exr(str(out / "NBF_Plane.exr"))
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--sun-core", "300"]) == 2
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--texture-size", "8",
                      "--direction-res", "8", "--epochs", "2", "--sun-core", "0"]) == 0
    assert json.loads((out / "summary.json").read_text())["sun_core"] == 0
    bpy.context.scene.nbf.sun_core = 16
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--texture-size", "8",
                      "--direction-res", "8", "--epochs", "2", "--sun-visibility", "decoded"]) == 0
    decoded = envmap.read_exr(str(out / "NBF_Plane.exr"))
    record = json.loads((out / "summary.json").read_text())
    assert record["sun_visibility"] == record["bake_neural_basis"]["sun_visibility"] == "DECODED"
    assert np.abs(decoded - exact).mean() < 0.1 * np.abs(exact).mean()
    bpy.context.scene.nbf.sun_visibility = 'BITS'
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--method", "PCA",
                      "--sun-visibility", "decoded"]) == 2
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--texture-size", "8",
                      "--direction-res", "8", "--epochs", "2", "--light-rotation", "network"]) == 0
    assert json.loads((out / "summary.json").read_text())["light_rotation"] == "NETWORK"
    via_r = envmap.read_exr(str(out / "NBF_Plane.exr"))
    assert not np.array_equal(via_r, exact) and np.abs(via_r - exact).mean() < 0.1 * np.abs(exact).mean()
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--method", "PCA",
                      "--light-rotation", "network"]) == 2
    bpy.context.scene.nbf.light_rotation = 'RESAMPLE'
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--method", "PCA"]) == 0
    assert batch.run(["--objects", "Nope", "--env", env, "--out", str(out)]) == 2
    assert batch.run(["--objects", "Plane", "--env", str(tmp_path / "x.exr"), "--out", str(out)]) == 2
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    assert batch.run(["--objects", "Cam", "--env", env, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "nbf: no object named Nope in this file" in err
    assert any(e.startswith("nbf: environment file not found") for e in err)
    assert err[-1] == "nbf: not a mesh: Cam: name mesh objects to bake"
    assert not any(p.name.startswith(".") for p in out.iterdir())
    # checked before any baking: a hidden object, a bad setting, an output folder that cannot be made
    bpy.data.objects["Plane"].hide_render = True
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out)]) == 2
    bpy.data.objects["Plane"].hide_render = False
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--direction-res", "10"]) == 2
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--epochs", "0"]) == 2
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--glossy-core", "-1"]) == 2
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert batch.run(["--objects", "Plane", "--env", env, "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "nbf: hidden or disabled for rendering: Plane: show them and enable them for rendering"
    assert err[1] == "nbf: --direction-res 10: use a multiple of 4 from 8 to 256"
    assert err[2] == "nbf: --epochs 0: use 1 to 10000"
    assert err[3] == "nbf: --glossy-core -1: use 0 to 256"
    assert err[4].startswith(f"nbf: cannot write to {blocker / 'sub'}")
    # past the settings' upper bounds too, which Blender would clamp without a word
    for flag, value, message in (("--texture-size", "8192", "use 8 to 4096"),
                                 ("--direction-res", "512", "use a multiple of 4 from 8 to 256"),
                                 ("--epochs", "20000", "use 1 to 10000")):
        assert batch.run(["--objects", "Plane", "--env", env, "--out", str(blocker / "sub"), flag, value]) == 2
        assert capsys.readouterr().err.strip().splitlines()[-1] == f"nbf: {flag} {value}: {message}"
    # NEURAL's settings with another method, a budget without one, a rotation that is not finite:
    # refused before any work, each in one line
    for args, message in ((["--method", "REFERENCE", "--sun-core", "4", "--epochs", "7"],
                           "--epochs, --sun-core: NEURAL's settings; use them with --method NEURAL"),
                          (["--method", "PCA", "--budget", "5000"], "--budget 5000: use 1 to 4096"),
                          (["--rotation", "nan", "0", "0"], "--rotation nan 0.0 0.0: give three finite angles"),
                          (["--env", "nosuchsky"], "no HDRI named 'nosuchsky' ships with Blender"),
                          (["--method", "HAAR_TPI", "--direction-res", "12"],
                           "--method HAAR_TPI: Haar wavelets need a power-of-two direction resolution")):
        where = str(out if "nosuchsky" in args else blocker / "sub")  # the folder is checked before the environment
        assert batch.run(["--objects", "Plane", "--env", env, "--out", where, *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"nbf: {message}"), err
    junk = tmp_path / "junk.exr"  # a file Blender cannot decode: refused before the bake, not at the shade
    junk.write_text("not an image")
    assert batch.run(["--objects", "Plane", "--env", str(junk), "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(f"nbf: cannot read {junk} as an image")
    assert str(junk) not in [bpy.path.abspath(i.filepath) for i in bpy.data.images]
    with pytest.raises(SystemExit) as stop:  # a usage mistake: one line too, not argparse's usage block
        batch.run(["--objects", "Plane", "--env", env, "--out", str(out), "--bogus"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and err == ["nbf: unrecognized arguments: --bogus (--help lists the options)"]
    # a bundled HDRI by name, a baseline's budget, and progress lines where Blender shows no bar
    assert batch.run(["--objects", "Plane", "--env", "studio", "--out", str(out), "--method", "PCA",
                      "--budget", "24", "--texture-size", "12"]) == 0
    assert bpy.context.scene.nbf.budget == 24 and "24 floats a texel" in bpy.context.scene.nbf.last_report
    assert "NBF: Bake Transport: 100%" in capsys.readouterr().out.splitlines()


def test_bvhtree_fallback_bakes_the_same_visibility(blender):
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(8)
    tris = scenes.all_triangles(receivers + occluders)
    albedo = np.full((len(s.texel_index), 3), 0.8, np.float32)
    a = BakeJob(s, tris, albedo, 8, backend="embreex").run()
    b = BakeJob(s, tris, albedo, 8, backend="bvhtree").run()
    assert b.stats["backend"] == "bvhtree" and b.stats["threads"] == 1
    assert BakeJob(s, tris, albedo, 256, backend="bvhtree").chunk_texels * 256 * 256 // 2 <= 1 << 18  # short steps
    assert (a.visibility() != b.visibility()).mean() < 2e-3  # edge-grazing rays may differ between tracers


@pytest.mark.parametrize("method", ["PCA", "SH", "HAAR", "SG"])
def test_compressed_methods_shade_close_to_reference(blender, method):
    bpy = blender
    setup_scene(bpy, size=16, n=16)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    reference = pixels(bpy, "NBF_Plane")[:, :3].copy()
    bpy.context.scene.nbf.method = method
    bpy.context.scene.nbf.budget = 192
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert method in bpy.context.scene.nbf.last_report and "floats a texel" in bpy.context.scene.nbf.last_report
    approx = pixels(bpy, "NBF_Plane")[:, :3]
    err = np.sqrt(((approx - reference) ** 2).sum() / (reference ** 2).sum())
    assert 0 < err < 0.2


def test_haar_triple_product_is_a_panel_method(blender):
    bpy = blender
    setup_scene(bpy, size=16, n=16)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    reference = pixels(bpy, "NBF_Plane")[:, :3].copy()
    sc = bpy.context.scene
    sc.nbf.method = 'HAAR_TPI'
    sc.nbf.budget = 4 * 16 * 16  # every coefficient of V and of the cosine: the exact integral
    assert bpy.ops.nbf.shade() == {'FINISHED'} and "HAAR_TPI" in sc.nbf.last_report
    np.testing.assert_allclose(pixels(bpy, "NBF_Plane")[:, :3], reference, rtol=1e-4, atol=1e-5 * reference.max())
    sc.nbf.budget = 192  # 48 coefficients each: an approximation, re-shaded on the budget change
    approx = pixels(bpy, "NBF_Plane")[:, :3]
    assert np.all(np.isfinite(approx)) and not np.allclose(approx, reference, rtol=1e-3)
    sc.nbf.method = 'REFERENCE'


def test_a_mesh_edited_after_baking_is_reported_stale(blender):
    bpy = blender
    recv, occ = setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    assert "stale" not in bpy.context.scene.nbf.last_report
    from nbf.operators import shade as shade_op

    assert shade_op.stale_notes(bpy.context, recv) == []
    occ[0].location.z += 0.5  # an occluder moved
    notes = shade_op.stale_notes(bpy.context, recv)
    assert len(notes) == 1 and "'Plane' changed since it was baked" in notes[0]
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # still shades, with the warning
    bpy.ops.nbf.bake_transport()
    assert shade_op.stale_notes(bpy.context, recv) == []


def test_an_unchanged_scene_is_not_baked_again(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    path = bpy.path.abspath(recv[0].nbf.bake_file)
    stamp = os.stat(path).st_mtime_ns
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert "1 unchanged object(s) not re-baked: Plane" in bpy.context.scene.nbf.last_report
    assert os.stat(path).st_mtime_ns == stamp
    bpy.ops.nbf.bake_transport(force=True)
    assert os.stat(path).st_mtime_ns != stamp and "Baked 1 object" in bpy.context.scene.nbf.last_report
    # a material change is a change
    stamp = os.stat(path).st_mtime_ns
    recv[0].material_slots[0].material.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value = (0.2, 0.4, 0.6, 1)
    bpy.ops.nbf.bake_transport()
    assert os.stat(path).st_mtime_ns != stamp
    # and so is a setting
    stamp = os.stat(path).st_mtime_ns
    bpy.context.scene.nbf.texture_size = 8
    bpy.ops.nbf.bake_transport()
    assert os.stat(path).st_mtime_ns != stamp


def test_an_unwritable_cache_folder_is_a_clear_error_and_keeps_earlier_bakes(blender, tmp_path):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    good = recv[0].nbf.bake_file
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    bpy.context.scene.nbf.cache_dir = str(blocker / "cache") + "/"
    with pytest.raises(RuntimeError, match="cannot write to"):
        bpy.ops.nbf.bake_transport(force=True)
    assert recv[0].nbf.bake_file == good and os.path.isfile(bpy.path.abspath(good))


def test_saved_file_links_bakes_relatively_and_reopens(blender, tmp_path):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.context.scene.nbf.cache_dir = "//nbf_cache/"
    blend = str(tmp_path / "project" / "scene.blend")
    os.makedirs(os.path.dirname(blend))
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    assert bpy.data.objects["Plane"].nbf.bake_file == "//nbf_cache/Plane.nbfbake.npz"
    before = pixels(bpy, "NBF_Plane").copy()
    bpy.ops.wm.save_mainfile()
    # move the whole project: the relative link still resolves
    moved = tmp_path / "moved"
    os.rename(tmp_path / "project", moved)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "scene.blend"))
    assert np.allclose(pixels(bpy, "NBF_Plane"), before)  # the packed texture came back
    for o in bpy.context.scene.objects:
        o.select_set(o.name == "Plane")
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.allclose(pixels(bpy, "NBF_Plane"), before, rtol=1e-5, atol=1e-6)


def test_the_first_save_brings_the_cache_beside_the_blend_and_nothing_is_redone(blender, tmp_path):
    bpy = blender
    _neural_setup(bpy)
    bpy.context.scene.nbf.cache_dir = "//nbf_cache/"  # the default: a temporary folder while unsaved
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    plane = bpy.data.objects["Plane"]
    temp_bake = plane.nbf.bake_file
    assert os.path.isabs(temp_bake) and os.path.isfile(temp_bake)
    blend = tmp_path / "project" / "scene.blend"
    os.makedirs(blend.parent)
    copy = tmp_path / "copy" / "copy.blend"  # Save Copy: the copy gets its files, the session stays unsaved
    os.makedirs(copy.parent)
    bpy.ops.wm.save_as_mainfile(filepath=str(copy), copy=True)
    assert not bpy.data.filepath and plane.nbf.bake_file == temp_bake
    assert (copy.parent / "nbf_cache" / os.path.basename(temp_bake)).is_file()
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    for prop in ("bake_file", "model_file", "latent_file"):
        stored = getattr(plane.nbf, prop)
        assert stored.startswith("//nbf_cache/"), (prop, stored)
        assert os.path.isfile(bpy.path.abspath(stored))
    assert os.path.isfile(temp_bake)  # copied: other unsaved files share the temporary folder
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    summary = json.loads(open(bpy.context.scene.nbf.last_report.rsplit("summary: ", 1)[-1]).read())
    assert summary["steps"]["bake"]["baked"] == [] and summary["steps"]["train"]["trained"] == []
    # Save As into another folder: the files follow, the old project keeps its own
    elsewhere = tmp_path / "elsewhere" / "scene2.blend"
    os.makedirs(elsewhere.parent)
    bpy.ops.wm.save_as_mainfile(filepath=str(elsewhere))
    assert plane.nbf.bake_file == "//nbf_cache/Plane.nbfbake.npz"
    assert os.path.isfile(bpy.path.abspath(plane.nbf.bake_file)) and str(elsewhere.parent) in \
        bpy.path.abspath(plane.nbf.bake_file)
    assert (blend.parent / "nbf_cache" / "Plane.nbfbake.npz").is_file()
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    summary = json.loads(open(bpy.context.scene.nbf.last_report.rsplit("summary: ", 1)[-1]).read())
    assert summary["steps"]["bake"]["baked"] == [] and summary["steps"]["train"]["trained"] == []
    bpy.ops.wm.save_mainfile()  # a plain save copies nothing
    assert plane.nbf.bake_file == "//nbf_cache/Plane.nbfbake.npz"


def test_object_names_that_sanitise_alike_get_their_own_cache_files(blender):
    import conftest

    bpy = blender
    common = conftest.extension_module().operators.common
    scene = bpy.context.scene
    names = ["Rock A", "Rock_A", "Камень", "Дерево", "Tree", "tree"]
    objs = [bpy.data.objects.new(n, bpy.data.meshes.new(n)) for n in names]
    paths = [common.bake_path(scene, o) for o in objs]
    assert len(set(p.lower() for p in paths)) == len(names)  # distinct even on a case-insensitive disk
    assert os.path.basename(paths[1]) == "Rock_A.nbfbake.npz"  # a safe, unique name is kept as it is
    assert all(os.path.basename(p).isascii() for p in paths)


def _panel_object_line(bpy) -> tuple:
    fake = type("P", (), {"layout": RecordingLayout()})()
    bpy.types.NBF_PT_main.draw(fake, bpy.context)
    name = bpy.context.active_object.name
    return next((k.get("text"), k.get("icon")) for n, a, k in fake.layout.calls
                if n == "label" and str(k.get("text", "")).startswith(f"{name}: "))


@pytest.mark.parametrize("name", ["Plane", "Rock A"])
def test_the_panel_says_when_a_bake_link_does_not_hold(blender, name):
    """"Rock A" is no safe file name: its bake file has a hashed stem (common.object_stem)."""
    import os

    bpy = blender
    recv, _ = setup_scene(bpy)
    plane = recv[0]
    plane.name = name
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert _panel_object_line(bpy) == (f"{name}: baked", 'CHECKMARK')
    copy = plane.copy()  # a duplicate copies the settings, its bake link too
    bpy.context.scene.collection.objects.link(copy)
    bpy.context.view_layer.objects.active = copy
    assert _panel_object_line(bpy) == (f"{copy.name}: shares '{name}''s bake (a copy): Bake Transport bakes its own",
                                       'ERROR')
    bpy.context.view_layer.objects.active = plane
    assert _panel_object_line(bpy) == (f"{name}: baked", 'CHECKMARK')  # the original owns it
    os.remove(bpy.path.abspath(plane.nbf.bake_file))
    assert _panel_object_line(bpy) == (f"{name}: its bake file is missing: Bake Transport", 'ERROR')


def test_force_re_bake_is_not_remembered_for_the_next_click(blender):
    """A button fills the properties it does not set from the last run (not bpy.ops calls): Force
    must not carry over from Force Re-bake to a plain Bake Transport click."""
    assert blender.ops.nbf.bake_transport.get_rna_type().properties["force"].is_skip_save


def test_instances_and_text_cast_shadows_as_in_cycles(blender):
    """A collection instance (an Empty), and a text object: Cycles shadows both, so the bake does."""
    import conftest

    bpy = blender
    ext = conftest.extension_module()
    extract = ext.operators.extract
    recv, _ = setup_scene(bpy, size=16, n=16)
    scene, layer = bpy.context.scene, bpy.context.view_layer

    def count():
        return len(extract.occluder_triangles(scene, layer, bpy.context.evaluated_depsgraph_get()))

    def lit():  # the plane's visible (texel, direction) pairs, after a bake of the scene as it is
        for o in scene.objects:
            o.select_set(o == recv[0])
        assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
        path = bpy.path.abspath(recv[0].nbf.bake_file)
        return int(ext.nbf_addon.bake.BakeResult.load(path).visibility().sum())

    before, open_sky = count(), lit()
    _, instance = collection_instance(bpy, 1.0, (0.0, 0.0, 0.8))
    assert count() == before + 12  # the instanced cube's triangles
    under_instance = lit()
    assert under_instance < open_sky  # it shadows the plane
    bpy.ops.object.text_add(location=(1.0, 1.0, 0.5))
    bpy.context.active_object.data.extrude = 0.05
    with_text = count()
    assert with_text > before + 12 and lit() < under_instance
    instance.hide_render = True  # hidden from renders: not in Cycles' shadows either
    assert count() == with_text - 12


def test_only_what_casts_shadows_in_cycles_occludes(blender):
    """Shadow ray visibility off, a collection disabled for rendering, an emitter hidden from
    renders: none of them shadows in Cycles, so none occludes in the bake. A particle scatter's
    instances are each at their own place though their mesh is made into triangles once."""
    import conftest

    bpy = blender
    extract = conftest.extension_module().operators.extract
    recv, occ = setup_scene(bpy, size=16, n=16)
    scene, layer = bpy.context.scene, bpy.context.view_layer

    def occluders():
        return extract.occluder_triangles(scene, layer, bpy.context.evaluated_depsgraph_get())

    every = len(occluders())
    pillar = sum(len(p.vertices) - 2 for p in occ[0].data.polygons)  # its triangles
    occ[0].visible_shadow = False
    assert len(occluders()) == every - pillar
    occ[0].visible_shadow = True
    hidden = bpy.data.collections.new("Hidden")
    scene.collection.children.link(hidden)
    for c in list(occ[0].users_collection):
        c.objects.unlink(occ[0])
    hidden.objects.link(occ[0])
    assert len(occluders()) == every
    hidden.hide_render = True  # the object renders nowhere else
    assert len(occluders()) == every - pillar
    for o in scene.objects:
        o.select_set(o == occ[0])
    with pytest.raises(RuntimeError, match="every selected mesh is hidden or disabled for rendering"):
        bpy.ops.nbf.bake_transport()  # nor is it baked as a receiver
    hidden.hide_render = False
    # a scatter of 30 cubes over a far emitter plane, the emitter hidden from renders
    bpy.ops.mesh.primitive_cube_add(size=0.1, location=(20.0, 0.0, 0.0))
    cube = bpy.context.active_object
    bpy.ops.mesh.primitive_plane_add(size=2.0, location=(20.0, 20.0, 0.0))
    emitter = bpy.context.active_object
    settings = emitter.modifiers.new("Scatter", 'PARTICLE_SYSTEM').particle_system.settings
    settings.count, settings.frame_end, settings.render_type, settings.instance_object = 30, 1, 'OBJECT', cube
    made = []
    local_mesh = extract._local_mesh
    extract._local_mesh = lambda obj: made.append(obj.name) or local_mesh(obj)
    try:
        tris = occluders()
    finally:
        extract._local_mesh = local_mesh
    assert len(tris) == every + 12 + 2 + 30 * 12  # the cube, the emitter, the instances
    assert made.count(cube.name) == 2  # the cube itself, and its instances' mesh once
    scattered = tris[every + 14:].reshape(30, 12, 3, 3).mean(axis=(1, 2))  # each cube's centre
    assert len(np.unique(np.round(scattered, 4), axis=0)) == 30  # each at its own particle
    assert np.allclose(scattered[:, :2], (20.0, 20.0), atol=1.2)
    emitter.show_instancer_for_render = False
    assert len(occluders()) == every + 12 + 30 * 12
    emitter.visible_shadow = False  # an instancer without shadows: its instances cast none either
    assert len(occluders()) == every + 12
    emitter.visible_shadow = True
    cube.visible_shadow = False  # the instances are the cube's: no shadow, none of them
    assert len(occluders()) == every
    cube.visible_shadow = True
    bpy.data.objects.remove(emitter)
    assert len(occluders()) == every + 12
    # a hair emitter (no instances) hidden from renders, as Blender hides it: not there either
    bpy.ops.mesh.primitive_plane_add(size=2.0, location=(20.0, -20.0, 0.0))
    hairy = bpy.context.active_object
    hair = hairy.modifiers.new("Hair", 'PARTICLE_SYSTEM').particle_system.settings
    hair.type, hair.count = 'HAIR', 10
    assert not hairy.is_instancer and len(occluders()) == every + 12 + 2
    hairy.show_instancer_for_render = False
    assert len(occluders()) == every + 12
    hairy.show_instancer_for_render = True
    # a collection instance whose Empty has Shadow off
    _, holder = collection_instance(bpy, 0.5, (-20.0, 0.0, 0.0), name="Holder")
    assert len(occluders()) == every + 12 + 2 + 12
    holder.visible_shadow = False
    assert len(occluders()) == every + 12 + 2


def test_image_texture_extension_and_interpolation_are_read_as_cycles_reads_them(blender):
    """The texture's map runs past the image on the right: Repeat wraps (blue there), Extend holds
    the edge, Clip is black past it; Closest takes whole pixels. A change of either re-bakes."""
    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    plane = recv[0]
    mesh = plane.data
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers[0].uv.foreach_get("vector", uv)
    texture_map = mesh.uv_layers.new(name="Texture")
    mapped = uv.reshape(-1, 2).copy()
    mapped[:, 0] = 0.25 + mapped[:, 0]  # u from 0.25 to 1.25: red, then blue, then past the edge
    texture_map.uv.foreach_set("vector", mapped.ravel())
    texture_map.active_render = True
    mesh.uv_layers.active = mesh.uv_layers[0]
    tex = _red_blue_texture(bpy, plane.material_slots[0].material)
    right = None
    for extension, expect in (('REPEAT', (1.0, 0.0, 0.0)), ('EXTEND', (0.0, 0.0, 1.0)), ('CLIP', (0.0, 0.0, 0.0))):
        tex.extension = extension
        albedo = _baked_albedo(bpy, plane)
        assert "unchanged" not in bpy.context.scene.nbf.last_report
        bake = conftest_bake(bpy, plane)
        u = (bake.texel_index % bake.texture_size + 0.5) / bake.texture_size  # the baked map's u of each texel
        right = u > 0.85  # the texture's u past 1.1
        assert np.allclose(albedo[right], expect, atol=1e-3), extension
    mapped[:, 0] = 0.75 + uv.reshape(-1, 2)[:, 0]  # past 1.6 on the right: Mirror reads red, Repeat blue
    texture_map.uv.foreach_set("vector", mapped.ravel())
    for extension, expect in (('MIRROR', (1.0, 0.0, 0.0)), ('REPEAT', (0.0, 0.0, 1.0))):
        tex.extension = extension
        assert np.allclose(_baked_albedo(bpy, plane)[right], expect, atol=1e-3), extension
    tex.image = bpy.data.images.new("two", 2, 1, float_buffer=True)  # one red pixel, one blue
    tex.image.pixels.foreach_set(np.array([1, 0, 0, 1, 0, 0, 1, 1], np.float32))
    blended = _baked_albedo(bpy, plane)
    assert ((blended[:, 0] > 0.05) & (blended[:, 0] < 0.95)).any()  # Linear blends the two pixels
    tex.interpolation = 'Closest'
    albedo = _baked_albedo(bpy, plane)
    assert "unchanged" not in bpy.context.scene.nbf.last_report
    assert set(np.unique(np.round(albedo[:, 0], 6))) <= {0.0, 1.0}  # whole pixels, red or blue, never a blend
    # Clip blends the edge pixels with the black past them, as a bilinear lookup does: at u = 0.99
    # of the 2-pixel image, 48% of the way from the blue pixel's centre to the black beyond
    import conftest

    sample = conftest.extension_module().operators.extract._sample_image
    at = np.array([[0.99, 0.5]])
    assert np.allclose(sample(tex.image, at, 'CLIP'), (0.0, 0.0, 0.52))
    assert np.allclose(sample(tex.image, at, 'EXTEND'), (0.0, 0.0, 1.0))
    assert np.allclose(sample(tex.image, np.array([[1.01, 0.5]]), 'CLIP'), 0.0)


def conftest_bake(bpy, obj):
    import conftest

    return conftest.extension_module().nbf_addon.bake.BakeResult.load(bpy.path.abspath(obj.nbf.bake_file))


def test_a_mesh_without_faces_is_refused_by_name(blender):
    bpy = blender
    recv, _ = setup_scene(bpy, env=None)
    mesh = bpy.data.meshes.new("Edges")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0)], [(0, 1)], [])
    edges = bpy.data.objects.new("Edges", mesh)
    bpy.context.scene.collection.objects.link(edges)
    for o in bpy.context.scene.objects:
        o.select_set(o == edges)
    for uv in (False, True):  # with no UV map it needs faces first, which no unwrap gives it
        if uv:
            mesh.uv_layers.new(name="UVMap")
        with pytest.raises(RuntimeError, match="'Edges' has no faces to bake"):
            bpy.ops.nbf.bake_transport()


def test_a_linked_object_is_refused_before_any_work(blender, tmp_path):
    bpy = blender
    setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # baked in the library file
    library = str(tmp_path / "library.blend")
    bpy.data.libraries.write(library, {bpy.data.objects["Plane"]})
    with bpy.data.libraries.load(library, link=True) as (src, dst):
        dst.objects = ["Plane"]
    linked = dst.objects[0]
    bpy.context.scene.collection.objects.link(linked)
    for o in bpy.context.scene.objects:
        o.select_set(o == linked)
    for op in (bpy.ops.nbf.bake_transport, bpy.ops.nbf.shade, bpy.ops.nbf.bake_neural_basis):
        with pytest.raises(RuntimeError, match="is linked from a library: its bake, material and settings would not"):
            op()
    bpy.context.view_layer.objects.active = linked  # the panel says so too, not "baked" nor "Bake Transport"
    assert _panel_object_line(bpy) == (f"{linked.name}: linked from a library: bake and shade it in its own file, "
                                       "or make it local", 'ERROR')


def test_edit_mode_with_a_modifier_it_hides_is_refused(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    plane = recv[0]
    mod = plane.modifiers.new("Sub", 'SUBSURF')
    mod.show_in_editmode = False
    bpy.context.view_layer.objects.active = plane
    bpy.ops.object.mode_set(mode='EDIT')
    try:
        with pytest.raises(RuntimeError, match="is in Edit Mode, where its modifiers Sub are off"):
            bpy.ops.nbf.bake_transport()
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}


def test_a_very_long_object_name_bakes(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    recv[0].name = "L" * 200
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert len(os.path.basename(bpy.path.abspath(recv[0].nbf.bake_file))) < 130


def test_bake_neural_basis_says_it_sets_the_scene_method(blender):
    bpy = blender
    recv, occ = _neural_setup(bpy)
    sc = bpy.context.scene
    cube = recv[0].copy()  # another receiver, beside the plane, shaded with REFERENCE first
    cube.data = recv[0].data.copy()
    cube.location.x += 6.0
    sc.collection.objects.link(cube)
    for o in sc.objects:
        o.select_set(o == cube)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}  # REFERENCE
    for o in sc.objects:
        o.select_set(o == recv[0])
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert sc.nbf.method == 'NEURAL'
    assert f"the scene's Method is now Neural (was Reference), and '{cube.name}', shaded before, keep their " \
           "textures until Bake Neural Basis runs on them" in sc.nbf.last_notes


def test_a_renamed_object_keeps_its_bake(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    recv[0].name = "Floor"
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert "NBF_Floor" in bpy.data.images


def test_a_renamed_object_is_not_baked_or_trained_again(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    old = {p: bpy.path.abspath(getattr(recv[0].nbf, p)) for p in ("bake_file", "model_file", "latent_file")}
    recv[0].name = "Floor"
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    steps = _summary(bpy)["steps"]
    assert steps["bake"]["baked"] == [] and steps["train"]["trained"] == [] and steps["encode"]["encoded"] == []
    for prop, path in old.items():  # its files under its new name, the old ones kept (an undone rename)
        new = bpy.path.abspath(getattr(recv[0].nbf, prop))
        assert os.path.basename(new).startswith("Floor.") and os.path.isfile(new) and os.path.isfile(path)
    assert np.allclose(pixels(bpy, "NBF_Floor"), before, rtol=1e-6, atol=1e-7)
    # an undo of that bake gives the links their old names back: the next bake links them again
    for prop, path in old.items():
        setattr(recv[0].nbf, prop, path)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    steps = _summary(bpy)["steps"]
    assert steps["bake"]["baked"] == [] and steps["train"]["trained"] == [] and steps["encode"]["encoded"] == []
    assert os.path.basename(bpy.path.abspath(recv[0].nbf.bake_file)) == "Floor.nbfbake.npz"
    # a copy of it shares its link while the original keeps the name: the copy bakes its own
    copy = recv[0].copy()
    bpy.context.scene.collection.objects.link(copy)
    recv[0].select_set(False)
    copy.select_set(True)
    bpy.context.view_layer.objects.active = copy
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    path = bpy.path.abspath(copy.nbf.bake_file)
    assert os.path.basename(path) == f"{copy.name}.nbfbake.npz" and os.path.isfile(path)
    assert os.path.basename(bpy.path.abspath(recv[0].nbf.bake_file)) == "Floor.nbfbake.npz"


def test_a_packed_environment_image_works(blender):
    bpy = blender
    setup_scene(bpy)
    bpy.context.scene.nbf.env_image.pack()
    bpy.ops.nbf.bake_transport()
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert pixels(bpy, "NBF_Plane")[:, :3].max() > 0


def test_glossy_and_diffuse_slots_on_one_mesh(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    import conftest

    shade_op = conftest.extension_module().operators.shade
    plane = recv[0]
    glossy_half(bpy, plane)
    shade_op._GLOSSY.clear()
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    bake = shade_op.shader_for(plane).bake
    assert bake.has_glossy and bake.has_diffuse
    diffuse_texels = bake.albedo.sum(axis=1) > 0
    assert np.all(bake.glossy_tint[diffuse_texels] == 0) and np.all(bake.glossy_tint[~diffuse_texels] > 0)
    px = pixels(bpy, "NBF_Plane")[bake.texel_index, :3]
    assert px[diffuse_texels].max() > 0 and px[~diffuse_texels].max() > 0
    # moving the camera changes the glossy texels only
    bpy.context.scene.camera.location = (3.0, 2.0, 3.0)
    bpy.ops.nbf.shade()
    moved = pixels(bpy, "NBF_Plane")[bake.texel_index, :3]
    assert np.allclose(moved[diffuse_texels], px[diffuse_texels])
    assert not np.allclose(moved[~diffuse_texels], px[~diffuse_texels])


def test_an_orthographic_camera_sees_every_glossy_texel_along_its_axis(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    glossy_half(bpy, recv[0], roughness=0.5)
    cam = bpy.context.scene.camera
    cam.rotation_euler = (0.6, 0.0, 0.3)
    cam.data.type = 'ORTHO'
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    first = pixels(bpy, "NBF_Plane").copy()
    cam.location = (2.0, -4.0, 3.5)  # a move: an orthographic view does not change
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.allclose(pixels(bpy, "NBF_Plane"), first, rtol=1e-4, atol=1e-6)
    cam.data.type = 'PERSP'  # where a perspective camera at that point sees the highlights move
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert not np.allclose(pixels(bpy, "NBF_Plane"), first, rtol=1e-2, atol=1e-3)
    cam.data.type = 'ORTHO'
    cam.rotation_euler = (0.2, 0.0, -0.5)  # turning it does
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert not np.allclose(pixels(bpy, "NBF_Plane"), first, rtol=1e-2, atol=1e-3)


def test_a_diffuse_scene_builds_no_glossy_shader(blender):
    bpy = blender
    import conftest

    shade_op = conftest.extension_module().operators.shade
    shade_op._GLOSSY.clear()
    setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    assert shade_op._GLOSSY == {}


def test_undo_after_a_bake_and_redo(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.ed.undo_push(message="before bake")
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    baked = bpy.data.objects["Plane"].nbf.bake_file
    bpy.ops.ed.undo_push(message="after bake")
    bpy.ops.ed.undo()
    assert bpy.data.objects["Plane"].nbf.bake_file == ""  # the link goes with the undone step
    for o in bpy.context.scene.objects:
        o.select_set(o.name == "Plane")
    with pytest.raises(RuntimeError, match="has no bake"):
        bpy.ops.nbf.shade()
    bpy.ops.ed.redo()
    assert bpy.data.objects["Plane"].nbf.bake_file == baked
    for o in bpy.context.scene.objects:
        o.select_set(o.name == "Plane")
    assert bpy.ops.nbf.shade() == {'FINISHED'}


def test_long_jobs_are_one_undo_step_and_not_repeated_on_the_ui_thread(blender):
    """Bake Transport, Train and Bake Neural Basis push their own undo step; Repeat Last (Shift+R)
    and a redo from Adjust Last Operation (F9), which call execute() and would run minutes of work
    blocking the UI thread with no progress bar and no Esc, are refused; F9 has nothing to change."""
    import types

    import conftest

    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.ops.ed.undo_push(message="before bake")
    assert bpy.ops.nbf.bake_transport('EXEC_DEFAULT', True) == {'FINISHED'}  # undo=True: as a button runs it
    baked = bpy.data.objects["Plane"].nbf.bake_file
    bpy.ops.ed.undo()
    assert bpy.data.objects["Plane"].nbf.bake_file == ""
    bpy.ops.ed.redo()  # the step the operator pushed itself
    assert bpy.data.objects["Plane"].nbf.bake_file == baked
    bpy.data.objects["Plane"].nbf.bake_file = ""
    base = conftest.extension_module().operators.common.ModalStart
    for op_class in (bpy.types.NBF_OT_bake_transport, bpy.types.NBF_OT_train, bpy.types.NBF_OT_bake_neural_basis):
        assert op_class.bl_options == {'REGISTER', 'UNDO'}, op_class
        for repeat in ({"is_repeat_last": True, "is_repeat": False}, {"is_repeat_last": False, "is_repeat": True}):
            op = _modal_instance(op_class, base=base)
            op.options, op.force = types.SimpleNamespace(**repeat), True
            assert op.execute(bpy.context) == {'CANCELLED'}
            assert op.reports[-1][0] == {'ERROR'} and "is not repeated from Repeat Last" in op.reports[-1][1]
    assert bpy.data.objects["Plane"].nbf.bake_file == ""  # nothing was baked
    force = bpy.ops.nbf.bake_transport.get_rna_type().properties["force"]
    assert force.is_hidden and force.is_skip_save  # Adjust Last Operation shows nothing to change


def test_two_scenes_in_one_file_keep_their_own_light(blender):
    bpy = blender
    import blender_scene

    setup_scene(bpy, env="courtyard")
    first = bpy.context.scene
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    bpy.ops.scene.new(type='FULL_COPY')
    second = bpy.context.scene
    assert second != first
    second.nbf.env_image = blender_scene.load_env("night")
    plane2 = next(o for o in second.objects if o.name.startswith("Plane"))
    for o in second.objects:
        o.select_set(o == plane2)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    a = pixels(bpy, "NBF_Plane")[:, :3].mean()
    b = pixels(bpy, f"NBF_{plane2.name}")[:, :3].mean()
    assert first.nbf.env_image.name.startswith("courtyard") and a != pytest.approx(b, rel=0.05)


def test_haar_at_a_direction_res_that_is_not_a_power_of_two(blender):
    bpy = blender
    setup_scene(bpy, n=12)
    bpy.ops.nbf.bake_transport()
    bpy.context.scene.nbf.method = 'HAAR'
    with pytest.raises(RuntimeError, match="power-of-two direction_res"):
        bpy.ops.nbf.shade()


def test_a_flattened_object_with_zero_scale_bakes(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    recv[0].scale = (1.0, 1.0, 0.0)  # flat already; a zero scale has no inverse
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.isfinite(pixels(bpy, "NBF_Plane")).all()


def test_moving_faces_to_another_slot_is_a_change(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    plane = recv[0]
    plane.data.materials.append(bpy.data.materials.new("second"))
    bpy.ops.nbf.bake_transport()
    path = bpy.path.abspath(plane.nbf.bake_file)
    stamp = os.stat(path).st_mtime_ns
    plane.data.polygons[0].material_index = 1
    bpy.ops.nbf.bake_transport()
    assert os.stat(path).st_mtime_ns != stamp


def test_setting_another_scenes_rotation_reshades_that_scene(blender):
    bpy = blender
    import conftest

    live = conftest.extension_module().operators.live
    setup_scene(bpy)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    first = bpy.context.scene
    other = bpy.data.scenes.new("Other")
    before = pixels(bpy, "NBF_Plane").copy()
    other.nbf.rotation = (0.0, 0.0, 1.0)  # not the scene with the shaded plane: nothing to do
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    count = live.STATS["reshades"]
    first.nbf.rotation = (0.0, 0.0, 1.0)
    assert live.STATS["reshades"] == count + 1


def test_a_glossy_roughness_below_the_direction_maps_reach_is_floored_with_a_warning(blender):
    bpy = blender
    from nbf_addon.glossy import roughness_floor

    recv, _ = setup_scene(bpy, n=16)
    scene_camera(bpy)
    nt = recv[0].material_slots[0].material.node_tree
    nt.nodes.remove(nt.nodes["Diffuse BSDF"])
    mirror = nt.nodes.new("ShaderNodeBsdfGlossy")
    mirror.distribution = 'GGX'
    mirror.inputs["Roughness"].default_value = 0.0
    nt.links.new(mirror.outputs["BSDF"], nt.nodes["Material Output"].inputs["Surface"])
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert roughness_floor(16) > 0.3
    assert pixels(bpy, "NBF_Plane")[:, :3].max() > 0.05  # a mirror is not black


def test_principled_metallic_and_roughness_give_a_ggx_lobe(blender):
    import conftest

    bpy = blender
    recv, _ = setup_scene(bpy)
    shade_op = conftest.extension_module().operators.shade
    scene_camera(bpy)
    mat = bpy.data.materials.new("metal")
    mat.use_nodes = True
    p = mat.node_tree.nodes["Principled BSDF"]
    p.inputs["Base Color"].default_value = (0.9, 0.6, 0.3, 1.0)
    p.inputs["Metallic"].default_value = 0.75
    p.inputs["Roughness"].default_value = 0.45
    recv[0].data.materials[0] = mat
    shade_op._GLOSSY.clear()
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    bake = shade_op.shader_for(recv[0]).bake
    assert np.allclose(bake.albedo, np.array([0.9, 0.6, 0.3]) * 0.25, atol=1e-6)
    assert np.allclose(bake.glossy_tint, np.array([0.9, 0.6, 0.3]) * 0.75, atol=1e-6)
    assert np.allclose(bake.roughness, 0.45)
    # Principled's default multiscatter GGX is shaded single-scatter, and says so; GGX does not warn
    assert p.distribution == 'MULTI_GGX' and "shaded as single-scatter GGX" in bpy.context.scene.nbf.last_notes
    p.distribution = 'GGX'
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert "single-scatter" not in bpy.context.scene.nbf.last_notes
    # editing Metallic makes the bake stale
    key = recv[0].nbf.content_hash
    p.inputs["Metallic"].default_value = 0.5
    states, _ = conftest.extension_module().operators.bake_transport.scene_state(bpy.context, [recv[0]])
    assert states[0][2] != key


def test_neural_after_a_rebake_says_the_model_is_stale(blender):
    bpy = blender
    recv, occ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    occ[0].location.x += 0.5  # an occluder moves: the bake changes, the model and latents do not
    bpy.context.view_layer.update()
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    with pytest.raises(RuntimeError, match="trained on an earlier bake"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}  # retrains, re-encodes, shades
    assert len(_summary(bpy)["steps"]["train"]["trained"]) == 1


def test_a_colour_change_traces_no_ray_and_does_not_retrain(blender):
    from nbf_addon.bake import BakeResult

    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane")[:, :3].copy()
    bake_before = BakeResult.load(bpy.path.abspath(recv[0].nbf.bake_file))
    diffuse = recv[0].material_slots[0].material.node_tree.nodes["Diffuse BSDF"]
    diffuse.inputs["Color"].default_value = (0.4, 0.4, 0.4, 1.0)  # half the albedo
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert "new materials only (visibility kept) 1" in bpy.context.scene.nbf.last_report
    steps = _summary(bpy)["steps"]
    assert steps["bake"]["baked"] == [] and steps["bake"]["new_materials_only"] == ["Plane"]
    assert steps["train"]["trained"] == [] and steps["encode"]["encoded"] == []  # the transport did not change
    after = pixels(bpy, "NBF_Plane")[:, :3]
    assert np.allclose(after, before * 0.5, rtol=1e-4, atol=1e-6)
    bake_after = BakeResult.load(bpy.path.abspath(recv[0].nbf.bake_file))
    assert np.array_equal(bake_after.visibility_bits, bake_before.visibility_bits)
    assert np.allclose(bake_after.albedo, 0.4) and bake_after.content_hash == recv[0].nbf.content_hash
    # the shading pass holds what was written, and the keys it carried over equal fresh ones
    import conftest
    from nbf_addon import neural

    _, held = conftest.extension_module().operators.shade.bake_of(recv[0])
    assert held is not bake_after and np.array_equal(held.albedo, bake_after.albedo) and held.memo
    assert neural.transport_key(held, "diffuse") == neural.transport_key(bake_after, "diffuse")
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # now current
    assert "1 unchanged object(s) not re-baked" in bpy.context.scene.nbf.last_report
    # a geometry change traces again
    recv[0].data.vertices[0].co.z += 0.05
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert "Baked 1 object" in bpy.context.scene.nbf.last_report


def test_modal_bake_transport_after_a_colour_change_finishes_at_once(blender):
    import conftest

    bpy = blender
    recv, _ = setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    recv[0].material_slots[0].material.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value = (0.1, 0.2, 0.3, 1)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_transport, base=conftest.extension_module().operators.common.ModalStart)
    op.force = False
    assert op._begin(ctx) == {'FINISHED'}  # nothing to trace: no timer, no modal handler
    assert ctx.window_manager.timers == [] and ctx.window_manager.handlers == []
    assert "new materials only, their visibility kept (no rays): Plane" in op.reports[-1][1]


def _two_object_transport_bake(bpy):
    import blender_scene
    import conftest

    setup_scene(bpy)
    second = blender_scene.mesh_object(scenes.default_scene()[0][0])
    second.location.z = -2.0
    second.select_set(True)
    ctx = _UIContext(bpy)
    op = _modal_instance(bpy.types.NBF_OT_bake_transport, base=conftest.extension_module().operators.common.ModalStart)
    op.force = False
    assert op._begin(ctx) == {'RUNNING_MODAL'} and len(op._jobs) == 2, op.reports
    return op, ctx


def test_modal_bake_transport_esc_keeps_the_finished_bakes(blender):
    bpy = blender
    op, ctx = _two_object_transport_bake(bpy)
    _tick(op, ctx, lambda r: op._index == 1)
    first, second = (bpy.data.objects[o.name] for o, _ in op._jobs)
    assert op.modal(ctx, _event('ESC')) == {'CANCELLED'}
    assert op.reports[-1][0] == {'WARNING'} and "kept the finished bakes (Baked 1 object" in op.reports[-1][1]
    assert os.path.isfile(bpy.path.abspath(first.nbf.bake_file)) and not second.nbf.bake_file
    _assert_released(bpy, ctx)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # the next bake skips the kept one
    assert "1 unchanged object(s) not re-baked" in bpy.context.scene.nbf.last_report


def test_modal_bake_transport_an_object_deleted_during_the_bake_is_named_and_the_rest_saved(blender):
    bpy = blender
    op, ctx = _two_object_transport_bake(bpy)
    _tick(op, ctx, lambda r: op._index == 1)  # the first traced, the second under way
    first, second = (o.name for o, _ in op._jobs)
    bpy.data.objects.remove(bpy.data.objects[first])  # the user deletes it meanwhile
    # and adds another object, which takes the free name: another object, not the one baked
    newcomer = bpy.data.objects.new(first, bpy.data.meshes.new("newcomer"))
    bpy.context.scene.collection.objects.link(newcomer)
    assert newcomer.name == first
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert "not saved, deleted during the bake: " + first in op.reports[-1][1]
    assert os.path.isfile(bpy.path.abspath(bpy.data.objects[second].nbf.bake_file))
    assert not newcomer.nbf.bake_file
    _assert_released(bpy, ctx)


def test_what_a_cancelled_run_kept_is_an_undo_step_of_its_own(blender):
    """Blender pushes no undo step for a run that ends CANCELLED: without one of its own, the next
    Ctrl+Z would go back past the bakes and models an Esc kept and drop their links."""
    bpy = blender
    op, ctx = _two_object_transport_bake(bpy)
    bpy.ops.ed.undo_push(message="before the bake")
    _tick(op, ctx, lambda r: op._index == 1)
    first = op._jobs[0][0].name
    assert op.modal(ctx, _event('ESC')) == {'CANCELLED'}
    kept = bpy.data.objects[first].nbf.bake_file
    assert kept
    bpy.ops.ed.undo()  # back to before the bake
    assert not bpy.data.objects[first].nbf.bake_file
    bpy.ops.ed.redo()  # and forward to the kept bake, a step of its own
    assert bpy.data.objects[first].nbf.bake_file == kept


def test_modal_bake_transport_dropped_by_blender_releases_everything(blender):
    bpy = blender
    op, ctx = _two_object_transport_bake(bpy)
    op.modal(ctx, _event('TIMER'))
    op.cancel(ctx)  # what Blender calls on a file load or quit
    _assert_released(bpy, ctx)
    assert all(j._pool is None for _, j in op._jobs)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # not left busy


def test_a_modal_bake_finishes_in_its_own_scene_after_a_scene_switch(blender):
    bpy = blender
    op, ctx = _two_object_transport_bake(bpy)
    first = bpy.context.scene
    _tick(op, ctx, lambda r: op._index == 1)
    other = bpy.data.scenes.new("Other")
    other.nbf.cache_dir = first.nbf.cache_dir + "other" + os.sep
    ctx.scene = other  # the top bar's scene switch passes through a running job
    assert _tick(op, ctx, lambda r: r != {'RUNNING_MODAL'}) == {'FINISHED'}, op.reports
    assert first.nbf.busy == "" and other.nbf.busy == "" and first.nbf.progress == 0.0
    assert "Baked 2 object" in first.nbf.last_report and not other.nbf.last_report
    for obj, _ in op._jobs:  # written to the first scene's cache, not the other's
        path = bpy.path.abspath(bpy.data.objects[obj.name].nbf.bake_file)
        assert os.path.isfile(path) and "other" not in os.path.relpath(path, bpy.path.abspath(first.nbf.cache_dir))
    assert bpy.types.NBF_OT_bake_transport.poll(bpy.context)


def test_a_modal_job_whose_scene_was_deleted_stops_and_releases_the_window(blender):
    bpy = blender
    op, ctx = _two_object_transport_bake(bpy)
    doomed = bpy.context.scene
    other = bpy.data.scenes.new("Other")
    ctx.scene = other
    bpy.data.scenes.remove(doomed)
    assert op.modal(ctx, _event('TIMER')) == {'CANCELLED'}
    assert "the scene this job started in was deleted" in op.reports[-1][1]
    assert ctx.window_manager.timers == [] and other.nbf.busy == ""


def test_a_file_saved_during_a_job_opens_idle(blender, tmp_path):
    bpy = blender
    setup_scene(bpy)
    bpy.context.scene.nbf.busy = "Training (Esc to cancel)"  # Ctrl+S under a modal Train
    bpy.context.scene.nbf.progress = 0.4
    path = str(tmp_path / "saved.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    assert bpy.context.scene.nbf.busy == "" and bpy.context.scene.nbf.progress == 0.0
    assert bpy.ops.nbf.bake_transport.poll()


def test_shade_says_when_the_glossy_model_keeps_another_lobe_core(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy, glossy=True)
    sc = bpy.context.scene
    sc.nbf.glossy_core = 8
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'} and "Lobe Core" not in sc.nbf.last_notes
    sc.nbf.glossy_core = 0  # read at the next training, not by Shade
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert "keeps a Lobe Core of 8, the panel says 0: run Bake Neural Basis" in sc.nbf.last_notes
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}  # retrains with it
    assert bpy.ops.nbf.shade() == {'FINISHED'} and "Lobe Core" not in sc.nbf.last_notes


def test_bake_neural_basis_asks_for_a_camera_before_it_bakes_glossy_objects(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy, glossy=True)
    bpy.context.scene.camera = None
    with pytest.raises(RuntimeError, match="'Plane' has glossy materials: add a scene camera"):
        bpy.ops.nbf.bake_neural_basis()
    assert recv[0].nbf.bake_file == ""  # nothing was traced first
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # a bake needs no camera; its glossy texels do
    with pytest.raises(RuntimeError, match="add a scene camera"):
        bpy.ops.nbf.bake_neural_basis()


def test_a_colour_turning_texels_black_retrains_the_diffuse_model(blender):
    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    diffuse = recv[0].material_slots[0].material.node_tree.nodes["Diffuse BSDF"]
    diffuse.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)  # no diffuse texel left
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # a diffuse-free object: nothing to refuse, black
    assert np.all(pixels(bpy, "NBF_Plane")[:, :3] == 0)
    diffuse.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    glossy_half(bpy, recv[0], roughness=0.5)  # half the texels leave the diffuse model's texels
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    with pytest.raises(RuntimeError, match="trained on an earlier bake"):
        bpy.ops.nbf.shade()
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert "Plane diffuse" in " ".join(_summary(bpy)["steps"]["train"]["trained"])


def test_one_nbf_job_at_a_time(blender):
    bpy = blender
    _neural_setup(bpy)
    bpy.context.scene.nbf.busy = "Training (Esc to cancel)"  # what a running modal Train shows
    for op in (bpy.ops.nbf.train, bpy.ops.nbf.bake_neural_basis, bpy.ops.nbf.bake_transport, bpy.ops.nbf.encode):
        assert not op.poll()
        with pytest.raises(RuntimeError, match="NBF is busy"):
            op()
    bpy.context.scene.nbf.busy = ""
    assert bpy.ops.nbf.bake_transport.poll()


def test_unregister_stops_a_running_training_worker(blender, tmp_path):
    import time

    import conftest

    bpy = blender
    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ext = conftest.extension_module()
    from nbf_addon import neural

    worker = ext.operators.neural.Worker(bpy.path.abspath(recv[0].nbf.bake_file), "diffuse", None,
                                         str(tmp_path / "m.safetensors"), neural.FitConfig(epochs=10000))
    end = time.monotonic() + 120
    while worker.poll() <= 0:  # training has started
        assert worker.running and time.monotonic() < end, worker.stderr
        time.sleep(0.05)
    ext.unregister()
    try:
        assert not worker.running and worker.proc.returncode in (130, -9)
    finally:
        ext.register()


def test_a_truncated_environment_exr_is_a_clear_error_and_keeps_the_texture(blender, tmp_path):
    bpy = blender
    setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    broken = tmp_path / "sky.exr"
    broken.write_bytes(open(envmap.bundled_hdri("forest"), "rb").read()[:4096])
    bpy.context.scene.nbf.env_image = bpy.data.images.load(str(broken))
    with pytest.raises(RuntimeError, match="sky.exr"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)


def test_selected_hidden_or_render_disabled_meshes_are_not_baked(blender):
    bpy = blender
    recv, occ = _neural_setup(bpy)
    cube = occ[0]
    cube.select_set(True)
    cube.hide_render = True
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert not cube.nbf.bake_file and recv[0].nbf.bake_file
    assert _summary(bpy)["skipped"]["not_baked_hidden_or_render_disabled"] == [cube.name]
    for o in bpy.context.scene.objects:
        o.select_set(o == cube)
    with pytest.raises(RuntimeError, match="hidden or disabled for rendering"):
        bpy.ops.nbf.bake_transport()
