"""Traced sun shadows through Blender: Shade, the stale-bake rules, and Blender's own ray cast."""
import numpy as np
import pytest

from nbf_addon import envmap, io, scenes, sphere, sun

SIZE = 32


def _sun_scene(bpy, tmp_path):
    import blender_scene

    recv, occ = blender_scene.default_scene()
    sky = scenes.sun_sky(256, sun_diameter_deg=3.0)
    path = str(tmp_path / "sun_sky.exr")
    io.write_exr(path, np.concatenate([sky, np.ones(sky.shape[:2] + (1,), np.float32)], axis=2))
    s = bpy.context.scene.nbf
    s.env_image = bpy.data.images.load(path)
    s.rotation = (0.0, 0.0, 0.4)
    s.texture_size, s.direction_res = SIZE, 16
    return recv[0], occ, sky


def _pixels(bpy, obj):
    px = np.empty(SIZE * SIZE * 4, np.float32)
    bpy.data.images[f"NBF_{obj.name}"].pixels.foreach_get(px)
    return px.reshape(-1, 4)


def test_shade_traces_the_sun_as_blenders_ray_cast_sees_it(blender, tmp_path):
    bpy = blender
    plane, _, sky = _sun_scene(bpy, tmp_path)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert "sun traced: 1 compact light" in bpy.context.scene.nbf.last_report
    from nbf_addon.bake import BakeResult

    bake = BakeResult.load(bpy.path.abspath(plane.nbf.bake_file))
    tracer = sun.SunTrace(bake, rays=16)
    tracer._uneven = lambda state: np.ones(len(state), bool)
    _, compact = sun.split(sky, 16)
    rotation = sphere.euler_xyz_matrix((0.0, 0.0, 0.4))
    traced = tracer.diffuse(tracer.trace(compact, rotation))
    dirs = compact.world_directions(rotation)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    from mathutils import Vector

    lit = traced[:, 0] > 0.5 * traced[:, 0].max()
    dark = np.nonzero(~lit & (traced[:, 0] < 0.01 * traced[:, 0].max()))[0]
    picks = list(np.nonzero(lit)[0][::97][:4]) + list(dark[::7][:4])
    checked = 0
    for t in picks:
        # Blender's ray cast from the texel's centre, as a check of the occluders the bake kept
        origin = Vector(bake.position[t] + 1e-4 * bake.normal[t])
        seen = np.array([not bpy.context.scene.ray_cast(depsgraph, origin, Vector(d))[0] for d in dirs], float)
        brute = (seen * np.maximum(dirs @ bake.normal[t], 0)) @ compact.energy / np.pi
        # the footprint's points may see more or less of a penumbra than the centre: fully lit and
        # fully shadowed texels agree
        if seen.all() or not seen.any():
            assert np.allclose(traced[t], brute, rtol=0.05, atol=1e-3 * traced.max())
            checked += 1
    assert checked >= 4


def test_a_bake_from_before_traced_suns_is_named(blender, tmp_path):
    bpy = blender
    plane, _, _ = _sun_scene(bpy, tmp_path)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    from nbf_addon.bake import BakeResult

    path = bpy.path.abspath(plane.nbf.bake_file)
    old = BakeResult.load(path)
    old.texel_triangle = None  # as a bake written before the sun's arrays were stored
    old.save(path)
    with pytest.raises(RuntimeError, match="predates traced sun shadows"):
        bpy.ops.nbf.shade()
    bpy.context.scene.nbf.sun_shadows = 'CELLS'
    assert bpy.ops.nbf.shade() == {'FINISHED'}


def test_moved_occluders_shade_as_baked_and_are_named(blender, tmp_path):
    """The sun is traced against what was baked; the stale bake is named, never silently mixed."""
    bpy = blender
    plane, occ, _ = _sun_scene(bpy, tmp_path)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    before = _pixels(bpy, plane)
    occ[0].location.x += 1.0
    bpy.context.view_layer.update()
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert "changed since it was baked" in bpy.context.scene.nbf.last_notes
    assert np.array_equal(_pixels(bpy, plane), before)


def test_cells_and_traced_differ_only_near_the_suns_shadows(blender, tmp_path):
    bpy = blender
    plane, _, _ = _sun_scene(bpy, tmp_path)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    traced = _pixels(bpy, plane)
    bpy.context.scene.nbf.sun_shadows = 'CELLS'
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    cells = _pixels(bpy, plane)
    # the same light in all: the plane's mean brightness agrees, the shadows move
    inner = traced[:, 3] > 0.5
    assert np.allclose(traced[inner, :3].mean(0), cells[inner, :3].mean(0), rtol=0.05)
    assert np.abs(traced[inner, :3] - cells[inner, :3]).max() > 0.1 * traced[inner, :3].max()
