"""REFERENCE agrees with Cycles: DIFFUSE {DIRECT, COLOR} bake of a plane with three occluders.

The world is Texture Coordinate (Generated) -> Mapping (POINT, rotation) -> Environment Texture, lit
by a training HDRI (courtyard) rotated about a non-vertical axis. Cycles runs 1024 samples without
adaptive sampling; the comparison skips texels within 2 of a UV border.
"""
import numpy as np
import pytest

from nbf_addon.raster import erode
from nbf_addon.shade import relative_rmse

SIZE = 64
ROTATION = (0.5, -0.4, 1.1)


@pytest.fixture(scope="module")
def cycles_scene(tmp_path_factory):
    import bpy

    import blender_scene
    import conftest

    conftest.extension_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    recv, _ = blender_scene.default_scene()
    image = blender_scene.load_env("courtyard")
    blender_scene.cycles_world(image, ROTATION)
    cycles = blender_scene.cycles_diffuse_bake(recv[0], SIZE, samples=1024)
    sc = bpy.context.scene
    sc.nbf.env_image = image
    sc.nbf.rotation = ROTATION
    sc.nbf.texture_size = SIZE
    sc.nbf.cache_dir = str(tmp_path_factory.mktemp("cache")) + "/"
    for o in sc.objects:
        o.select_set(o == recv[0])
    return bpy, recv[0], cycles


@pytest.mark.parametrize("direction_res, bound", [(64, 0.05), (128, 0.03)])
def test_reference_matches_cycles(cycles_scene, direction_res, bound):
    bpy, plane, cycles = cycles_scene
    bpy.context.scene.nbf.direction_res = direction_res
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    img = bpy.data.images[f"NBF_{plane.name}"]
    px = np.empty(SIZE * SIZE * 4, np.float32)
    img.pixels.foreach_get(px)
    px = px.reshape(-1, 4)
    inner = erode(px[:, 3].reshape(SIZE, SIZE) > 0.5, 2).ravel()
    assert inner.sum() > 0.8 * SIZE * SIZE
    err = relative_rmse(px[inner, :3], cycles[inner, :3])
    print(f"direction_res {direction_res}: relative RMSE against Cycles {err:.4f}")
    assert err <= bound
    # and the mean brightness agrees closely: no convention is off by a factor or a mirror
    assert np.allclose(px[inner, :3].mean(0), cycles[inner, :3].mean(0), rtol=0.01)


GLOSSY_CAMERA = (0.5, -6.0, 4.0)


@pytest.fixture(scope="module")
def cycles_glossy_scene(tmp_path_factory):
    """The same scene with a Glossy BSDF (GGX, roughness 0.4) plane, baked by Cycles toward a camera."""
    import bpy

    import blender_scene
    import conftest

    conftest.extension_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    recv, _ = blender_scene.default_scene()
    plane = recv[0]
    nt = plane.material_slots[0].material.node_tree
    nt.nodes.remove(nt.nodes["Diffuse BSDF"])
    glossy = nt.nodes.new("ShaderNodeBsdfGlossy")
    glossy.distribution = 'GGX'
    glossy.inputs["Roughness"].default_value = 0.4
    glossy.inputs["Color"].default_value = (0.9, 0.7, 0.5, 1.0)
    nt.links.new(glossy.outputs["BSDF"], nt.nodes["Material Output"].inputs["Surface"])
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location = GLOSSY_CAMERA
    bpy.context.scene.camera = cam
    image = blender_scene.load_env("courtyard")
    blender_scene.cycles_world(image, ROTATION)
    bpy.context.scene.render.bake.view_from = 'ACTIVE_CAMERA'
    cycles = blender_scene.cycles_diffuse_bake(plane, SIZE, samples=512, bake_type='GLOSSY')
    sc = bpy.context.scene
    sc.nbf.env_image = image
    sc.nbf.rotation = ROTATION
    sc.nbf.texture_size = SIZE
    sc.nbf.direction_res = 64
    sc.nbf.cache_dir = str(tmp_path_factory.mktemp("cache")) + "/"
    for o in sc.objects:
        o.select_set(o == plane)
    return bpy, plane, cycles


def test_glossy_reference_matches_cycles_toward_the_camera(cycles_glossy_scene):
    bpy, plane, cycles = cycles_glossy_scene
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    px = np.empty(SIZE * SIZE * 4, np.float32)
    bpy.data.images[f"NBF_{plane.name}"].pixels.foreach_get(px)
    px = px.reshape(-1, 4)
    inner = erode(px[:, 3].reshape(SIZE, SIZE) > 0.5, 2).ravel()
    err = relative_rmse(px[inner, :3], cycles[inner, :3])
    print(f"glossy, direction_res 64: relative RMSE against Cycles {err:.4f}")
    assert err <= 0.04
    assert np.allclose(px[inner, :3].mean(0), cycles[inner, :3].mean(0), rtol=0.02)


def test_glossy_without_a_camera_is_a_clear_error(cycles_glossy_scene):
    bpy, plane, _ = cycles_glossy_scene
    camera = bpy.context.scene.camera
    bpy.context.scene.camera = None
    try:
        with pytest.raises(RuntimeError, match="glossy materials: add a scene camera"):
            bpy.ops.nbf.shade()
    finally:
        bpy.context.scene.camera = camera
