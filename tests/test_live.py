"""The driver pass: re-shade on rotation, keyframe and environment changes, and only then."""
import functools
import os
import sys
import time

import numpy as np
import pytest

from test_blender import glossy_half, pixels, scene_camera, setup_scene


@pytest.fixture
def live_scene(blender):
    bpy = blender
    import conftest

    live = conftest.extension_module().operators.live
    recv, _ = setup_scene(bpy, size=16, n=16, rotation=(0.0, 0.0, 0.0))
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    return bpy, live


def test_a_rotation_change_reshades_and_the_same_value_does_not(live_scene):
    bpy, live = live_scene
    before = pixels(bpy, "NBF_Plane").copy()
    count = live.STATS["reshades"]
    bpy.context.scene.nbf.rotation = (0.0, 0.0, 2.0)
    assert live.STATS["reshades"] == count + 1
    after = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(after, before)
    bpy.context.scene.nbf.rotation = (0.0, 0.0, 2.0)  # unchanged
    assert live.STATS["reshades"] == count + 1
    assert np.array_equal(pixels(bpy, "NBF_Plane"), after)


def test_an_object_in_two_scenes_is_shaded_under_the_light_of_the_scene_that_asks(live_scene):
    bpy, live = live_scene
    first = bpy.context.scene
    under_first = pixels(bpy, "NBF_Plane").copy()
    other = bpy.data.scenes.new("Other")
    other.collection.objects.link(bpy.data.objects["Plane"])  # one object, one NBF image, two lights
    other.nbf.env_image, other.nbf.method = first.nbf.env_image, first.nbf.method
    other.nbf.rotation = (0.0, 0.0, 2.0)  # the other scene's light goes into the shared image
    under_other = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(under_other, under_first)
    count = live.STATS["reshades"]
    live.on_frame_change(first)  # a frame (a render) of the first scene: its light again
    assert live.STATS["reshades"] == count + 1
    assert np.allclose(pixels(bpy, "NBF_Plane"), under_first, rtol=1e-6, atol=1e-7)
    live.on_frame_change(first)  # nothing changed since
    assert live.STATS["reshades"] == count + 1
    live.on_frame_change(other)
    assert np.allclose(pixels(bpy, "NBF_Plane"), under_other, rtol=1e-6, atol=1e-7)
    live.on_frame_change(first)
    bpy.context.window.scene = other
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # Shade in the other scene writes its light
    assert np.allclose(pixels(bpy, "NBF_Plane"), under_other, rtol=1e-6, atol=1e-7)
    live.on_frame_change(first)
    assert np.allclose(pixels(bpy, "NBF_Plane"), under_first, rtol=1e-6, atol=1e-7)
    count = live.STATS["reshades"]
    live.on_undo()  # an undo moves neither scene's light: the shared image keeps what it shows
    assert live.STATS["reshades"] == count
    assert np.allclose(pixels(bpy, "NBF_Plane"), under_first, rtol=1e-6, atol=1e-7)
    bpy.context.window.scene = first
    bpy.data.scenes.remove(other)


def test_a_live_reshade_at_a_new_texture_size_keeps_the_material_wired(live_scene):
    bpy, live = live_scene
    sc = bpy.context.scene
    sc.nbf.texture_size = 32
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # re-baked, not shaded
    sc.nbf.rotation = (0.0, 0.0, 1.5)  # the live pass writes the 32^2 result
    image = bpy.data.images["NBF_Plane"]
    assert tuple(image.size) == (32, 32) and "NBF_Plane.nbf-resized" not in bpy.data.images
    nodes = bpy.data.objects["Plane"].active_material.node_tree.nodes
    assert nodes["NBF Texture"].image == image


def test_undo_and_redo_of_a_rotation_reshade(live_scene):
    bpy, live = live_scene
    sc = bpy.context.scene
    before = pixels(bpy, "NBF_Plane").copy()
    bpy.ops.ed.undo_push(message="shaded")
    sc.nbf.rotation = (0.0, 0.0, 2.0)
    bpy.ops.ed.undo_push(message="rotated")
    turned = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(turned, before)
    bpy.ops.ed.undo()
    sc = bpy.context.scene
    assert tuple(sc.nbf.rotation) == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(pixels(bpy, "NBF_Plane"), before, rtol=1e-6, atol=1e-7)
    bpy.ops.ed.redo()
    assert tuple(bpy.context.scene.nbf.rotation) == (0.0, 0.0, 2.0)
    np.testing.assert_allclose(pixels(bpy, "NBF_Plane"), turned, rtol=1e-6, atol=1e-7)


def test_live_result_equals_an_explicit_shade_in_background(live_scene):
    bpy, live = live_scene
    bpy.context.scene.nbf.rotation = (0.7, -0.2, 1.3)
    driven = pixels(bpy, "NBF_Plane").copy()
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), driven, rtol=1e-6, atol=1e-7)


def test_keyframed_rotation_reshades_frame_by_frame(live_scene):
    bpy, live = live_scene
    scene = bpy.context.scene
    scene.nbf.rotation = (0.0, 0.0, 0.0)
    scene.keyframe_insert('nbf.rotation', frame=1)
    scene.nbf.rotation = (0.0, 0.0, 3.0)
    scene.keyframe_insert('nbf.rotation', frame=11)
    scene.frame_set(1)
    at_1 = pixels(bpy, "NBF_Plane").copy()
    count = live.STATS["reshades"]
    scene.frame_set(6)
    assert live.STATS["reshades"] == count + 1
    assert scene.nbf.rotation[2] == pytest.approx(1.5, abs=0.3)
    at_6 = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(at_6, at_1)
    bpy.ops.nbf.shade()  # the exact shade at frame 6's rotation matches what the handler made
    assert np.allclose(pixels(bpy, "NBF_Plane"), at_6, rtol=1e-6, atol=1e-7)
    scene.frame_set(1)
    assert np.allclose(pixels(bpy, "NBF_Plane"), at_1, rtol=1e-6, atol=1e-7)


def test_frame_change_without_animation_does_nothing(live_scene):
    bpy, live = live_scene
    count = live.STATS["reshades"]
    for f in (2, 3, 4):
        bpy.context.scene.frame_set(f)
    assert live.STATS["reshades"] == count


def test_an_environment_swap_reshades(live_scene):
    bpy, live = live_scene
    import blender_scene

    before = pixels(bpy, "NBF_Plane").copy()
    count = live.STATS["reshades"]
    bpy.context.scene.nbf.env_image = blender_scene.load_env("studio")
    assert live.STATS["reshades"] == count + 1
    assert not np.allclose(pixels(bpy, "NBF_Plane"), before)


def test_method_change_reshades(live_scene):
    bpy, live = live_scene
    count = live.STATS["reshades"]
    bpy.context.scene.nbf.budget = 48  # REFERENCE has no budget: nothing to redo
    assert live.STATS["reshades"] == count
    bpy.context.scene.nbf.method = 'PCA'
    assert live.STATS["reshades"] == count + 1
    bpy.context.scene.nbf.budget = 16  # PCA's storage: shaded again
    assert live.STATS["reshades"] == count + 2


def test_the_rotation_network_path_reshades_and_stays_near_the_exact_light(blender):
    bpy = blender
    import conftest

    live = conftest.extension_module().operators.live
    setup_scene(bpy, size=16, n=16, rotation=(0.3, -0.2, 1.1))
    sc = bpy.context.scene
    sc.nbf.sun_shadows = 'CELLS'  # the Sun Core below integrates a sun that stays in the map
    sc.nbf.train_epochs = 3
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'} and sc.nbf.method == 'NEURAL'
    exact = pixels(bpy, "NBF_Plane")[:, :3].copy()
    count = live.STATS["reshades"]
    sc.nbf.light_rotation = 'NETWORK'  # the light latent, rotated by R: a new light, shaded again
    assert live.STATS["reshades"] == count + 1
    via_r = pixels(bpy, "NBF_Plane")[:, :3].copy()
    assert not np.array_equal(via_r, exact)
    assert np.sqrt(np.mean((via_r - exact) ** 2) / np.mean(exact ** 2)) < 0.05
    sc.nbf.rotation = (0.3, -0.2, 2.0)
    assert live.STATS["reshades"] == count + 2
    sc.nbf.sun_core = 0  # the sun through the network too: shaded again, and differently
    assert live.STATS["reshades"] == count + 3
    no_sun = pixels(bpy, "NBF_Plane")[:, :3].copy()
    sc.nbf.sun_core = 16
    assert live.STATS["reshades"] == count + 4 and not np.array_equal(pixels(bpy, "NBF_Plane")[:, :3], no_sun)
    sc.nbf.sun_core = 16  # the same value: nothing to redo
    assert live.STATS["reshades"] == count + 4
    bits = pixels(bpy, "NBF_Plane")[:, :3].copy()
    sc.nbf.sun_visibility = 'DECODED'  # the sun's visibility read off the latent: shaded again, near the bits'
    assert live.STATS["reshades"] == count + 5
    decoded = pixels(bpy, "NBF_Plane")[:, :3]
    assert np.sqrt(np.mean((decoded - bits) ** 2) / np.mean(bits ** 2)) < 0.05
    sc.nbf.sun_visibility = 'BITS'
    assert live.STATS["reshades"] == count + 6 and np.array_equal(pixels(bpy, "NBF_Plane")[:, :3], bits)
    driven = pixels(bpy, "NBF_Plane").copy()
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # Shade uses R too, and gives what the driver pass gave
    assert np.allclose(pixels(bpy, "NBF_Plane"), driven, rtol=1e-6, atol=1e-7)
    # an environment edited in place (same name, size and file) is encoded again: R is linear and
    # the sun threshold scales with the map, so twice the pixels shade twice as bright
    env = sc.nbf.env_image
    px = np.empty(env.size[0] * env.size[1] * env.channels, np.float32)
    env.pixels.foreach_get(px)
    px[np.arange(len(px)) % env.channels < 3] *= 2.0
    env.pixels.foreach_set(px)
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    np.testing.assert_allclose(pixels(bpy, "NBF_Plane")[:, :3], 2.0 * driven[:, :3], rtol=1e-3, atol=1e-6)
    px[np.arange(len(px)) % env.channels < 3] *= 0.5
    env.pixels.foreach_set(px)
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    # other methods always take the exact light: the setting is ignored
    sc.nbf.method = 'REFERENCE'
    reference = pixels(bpy, "NBF_Plane").copy()
    sc.nbf.light_rotation = 'RESAMPLE'
    live.forget(sc)
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.allclose(pixels(bpy, "NBF_Plane"), reference, rtol=1e-6, atol=1e-7)
    # R's rotations and the relights started the extension's helper thread; unregistering stops it
    ext = conftest.extension_module()
    splat = ext.nbf_addon.linalg.helper
    assert splat.cache_info().currsize == 1
    threads = list(splat()._threads)  # the objects: a test module's own copy names its thread alike
    assert threads and all(t.is_alive() for t in threads)
    ext.unregister()
    assert splat.cache_info().currsize == 0 and not any(t.is_alive() for t in threads)
    ext.register()


def test_the_rotation_network_path_in_the_viewport_gives_what_shade_gives(blender, viewport):
    bpy = blender
    live = viewport
    setup_scene(bpy, size=16, n=16)
    sc = bpy.context.scene
    sc.nbf.train_epochs = 3
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    sc.nbf.light_rotation = 'NETWORK'
    _fast_light_built(live, sc)
    sc.nbf.rotation = (0.1, 0.4, -2.0)  # a drag: the interactive light is R's too
    dragged = pixels(bpy, "NBF_Plane").copy()
    assert _settle(live, sc) is None  # the settled pass builds R's light in the worker, from the same code
    settled = pixels(bpy, "NBF_Plane").copy()
    # the same light but for the rotation's rounding in the exact pass's key (a sun sub-pixel may
    # land in the next texel)
    assert np.allclose(settled, dragged, rtol=1e-3, atol=1e-6)
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.allclose(pixels(bpy, "NBF_Plane"), settled, rtol=1e-6, atol=1e-7)


def _two_planes(bpy, **settings):
    """The default scene at 16^2 texels and directions with a second plane beside the first, both selected."""
    recv, _ = setup_scene(bpy, size=16, n=16, **settings)
    second = recv[0].copy()
    second.data = recv[0].data.copy()
    second.location.x = 10.0
    bpy.context.scene.collection.objects.link(second)
    second.select_set(True)


@pytest.mark.parametrize("rotation", ["RESAMPLE", "NETWORK"])
def test_objects_that_share_a_direction_res_rotate_the_light_once(blender, monkeypatch, rotation):
    bpy = blender
    import conftest

    live = conftest.extension_module().operators.live
    _two_planes(bpy)
    sc = bpy.context.scene
    sc.nbf.train_epochs = 2
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    names = [o.name for o in live.shaded_objects(sc)]
    assert len(names) == 2
    sc.nbf.light_rotation = rotation
    calls = []
    real = live._fast_light
    monkeypatch.setattr(live, "_fast_light", lambda scene, n, **kw: calls.append(n) or real(scene, n, **kw))
    before = {n: pixels(bpy, f"NBF_{n}").copy() for n in names}
    sc.nbf["rotation"] = (0.1, 0.0, 2.5)  # no update callback: the interactive pass alone
    assert live.reshade(sc, exact=False)
    assert calls == [16]  # one light for both objects
    for n in names:  # and both shaded under it
        assert not np.array_equal(pixels(bpy, f"NBF_{n}"), before[n])


def test_an_object_the_live_pass_cannot_shade_does_not_stop_the_others(blender, capsys):
    bpy = blender
    import conftest

    ext = conftest.extension_module()
    live, shade = ext.operators.live, ext.operators.shade
    _two_planes(bpy, rotation=(0.0, 0.0, 0.0))
    sc = bpy.context.scene
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    objs = live.shaded_objects(sc)
    assert len(objs) == 2
    lost, kept = objs
    os.remove(bpy.path.abspath(lost.nbf.bake_file))  # whichever comes first loses its bake
    shade._BAKES.clear()
    before = {o.name: pixels(bpy, f"NBF_{o.name}").copy() for o in objs}
    capsys.readouterr()
    sc.nbf.rotation = (0.0, 0.0, 2.0)
    assert not np.allclose(pixels(bpy, f"NBF_{kept.name}"), before[kept.name])  # relit
    assert np.array_equal(pixels(bpy, f"NBF_{lost.name}"), before[lost.name])  # kept as it was
    assert sc.nbf.last_report == f"Live update skipped: '{lost.name}' has no bake: run Bake Transport (nbf.bake_transport) first"
    sc.nbf.rotation = (0.0, 0.0, 2.5)  # said once on stderr in background mode, not every step
    assert capsys.readouterr().err.count(f"'{lost.name}' has no bake") == 1


def test_handlers_are_registered_once_and_removed(live_scene):
    bpy, live = live_scene
    import conftest

    ext = conftest.extension_module()

    def ours():
        return [h for hs in (bpy.app.handlers.frame_change_post, bpy.app.handlers.save_pre,
                             bpy.app.handlers.load_post, bpy.app.handlers.depsgraph_update_post,
                             bpy.app.handlers.save_post, bpy.app.handlers.undo_post, bpy.app.handlers.redo_post,
                             bpy.app.handlers.render_init, bpy.app.handlers.render_complete,
                             bpy.app.handlers.render_cancel)
                for h in hs if h.__module__.endswith("operators.live")]

    for _ in range(3):
        ext.register()
    assert len(ours()) == 10
    ext.unregister()
    assert ours() == []
    ext.register()
    assert len(ours()) == 10


def test_a_renamed_object_keeps_being_shaded_live_and_its_texture_follows_the_name(live_scene):
    bpy, live = live_scene
    plane = bpy.data.objects["Plane"]
    plane.name = "Floor"
    before = pixels(bpy, "NBF_Plane").copy()
    bpy.context.scene.nbf.rotation = (0.0, 0.0, 2.0)
    assert "NBF_Floor" in bpy.data.images and "NBF_Plane" not in bpy.data.images
    assert plane.active_material.node_tree.nodes["NBF Texture"].image.name == "NBF_Floor"
    assert not np.allclose(pixels(bpy, "NBF_Floor"), before)


def test_a_copy_of_a_shaded_object_does_not_take_its_texture(live_scene):
    bpy, live = live_scene
    plane = bpy.data.objects["Plane"]
    copy = plane.copy()  # shares the material and the settings, the bake link too
    bpy.context.scene.collection.objects.link(copy)
    assert live.shaded_objects(bpy.context.scene) == [plane]
    assert "NBF_Plane" in bpy.data.images


@pytest.mark.parametrize("name", ["L" * 255, "é" * 127])
def test_an_object_name_at_blender_s_length_limit_is_shaded_live_and_batch_named(blender, name):
    """NBF_<name> past Blender's 255-byte limit would be cut by Blender, and the texture then not
    found (a new image at every shade, no live pass): it is cut with a hash of the name."""
    import conftest

    bpy = blender
    common = conftest.extension_module().operators.common
    live = conftest.extension_module().operators.live
    recv, _ = setup_scene(bpy, size=16, n=16, rotation=(0.0, 0.0, 0.0))
    plane = recv[0]
    plane.name = name
    assert plane.name == name  # within Blender's limit itself
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    image = common.result_image_name(plane)
    assert len(image.encode()) <= 255 and image in bpy.data.images
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # shaded again into the same image, not a second one
    assert [i.name for i in bpy.data.images if i.name.startswith("NBF_")] == [image]
    copy = plane.copy()  # a copy has its own (cut) name and does not take the original's texture
    bpy.context.scene.collection.objects.link(copy)
    assert live.shaded_objects(bpy.context.scene) == [plane] and image in bpy.data.images
    count = live.STATS["reshades"]
    bpy.context.scene.nbf.rotation = (0.0, 0.0, 2.0)
    assert live.STATS["reshades"] == count + 1
    import importlib.util

    spec = importlib.util.spec_from_file_location("nbf_batch", os.path.join(os.path.dirname(__file__), "..",
                                                                            "scripts", "nbf_batch.py"))
    nbf_batch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(nbf_batch)
    assert nbf_batch.result_image_name(name) == image
    assert len((".tmp-" + nbf_batch.output_name(name)).encode()) <= 255


def test_a_bake_file_baked_again_behind_the_link_is_skipped_and_said(live_scene):
    """An undone re-bake restores the object's link and hash, not the file the re-bake wrote."""
    bpy, live = live_scene
    plane = bpy.data.objects["Plane"]
    before = pixels(bpy, "NBF_Plane").copy()
    plane.nbf.content_hash = "an earlier bake"
    bpy.context.scene.nbf.rotation = (0.0, 0.0, 2.0)
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    assert "'Plane': its bake file belongs to another bake" in bpy.context.scene.nbf.last_report


def test_follow_camera_turned_on_follows_a_camera_moved_while_it_was_off(blender, viewport):
    bpy = blender
    live = viewport
    recv, scene = _glossy_shaded(bpy)
    _settle(live, scene)  # what the set-up left to settle
    scene.nbf.follow_camera = False
    scene.camera.location = (2.0, -3.0, 2.0)
    bpy.context.view_layer.update()
    live.on_depsgraph_update(scene)
    assert scene.name not in live._PENDING  # the move is not followed
    before = pixels(bpy, "NBF_Plane").copy()
    scene.nbf.follow_camera = True
    assert scene.name in live._PENDING
    _settle(live, scene)
    assert not np.allclose(pixels(bpy, "NBF_Plane"), before)


def test_disabling_the_extension_lets_go_of_its_caches(live_scene):
    bpy, live = live_scene
    import conftest

    ext = conftest.extension_module()
    shade = ext.operators.shade
    assert shade._BAKES and live._LAST_KEY
    ext.unregister()
    ext.register()
    assert not shade._BAKES and not shade._SHADERS and not shade._LIGHTS and not live._LAST_KEY


def test_unshaded_objects_are_left_alone(blender):
    bpy = blender
    import conftest

    live = conftest.extension_module().operators.live
    setup_scene(bpy)
    bpy.ops.nbf.bake_transport()  # baked but never shaded
    count = live.STATS["reshades"]
    bpy.context.scene.nbf.rotation = (0.1, 0.2, 0.3)
    assert live.STATS["reshades"] == count and "NBF_Plane" not in bpy.data.images


def test_an_animation_render_shades_each_frame_under_its_rotation(live_scene, tmp_path):
    """bpy.ops.render.render(animation=True), as F12 animation and `blender -b -a` run it."""
    bpy, live = live_scene
    from nbf_addon import envmap

    scene = bpy.context.scene
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    cam.location = (0.0, 0.0, 8.0)
    scene.camera = cam
    scene.render.engine = 'CYCLES'
    scene.cycles.samples = 4
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = 24
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = 'OPEN_EXR'
    scene.nbf.rotation = (0.0, 0.0, 0.0)
    scene.keyframe_insert('nbf.rotation', frame=1)
    scene.nbf.rotation = (1.2, 0.0, 3.0)
    scene.keyframe_insert('nbf.rotation', frame=2)
    scene.frame_start, scene.frame_end = 1, 2
    scene.render.filepath = str(tmp_path / "f_")
    bpy.ops.render.render(animation=True)
    frame1 = envmap.read_exr(str(tmp_path / "f_0001.exr"))
    frame2 = envmap.read_exr(str(tmp_path / "f_0002.exr"))
    # a still render with the rotation set by hand and shaded explicitly
    scene.animation_data_clear()
    scene.nbf.rotation = (1.2, 0.0, 3.0)
    bpy.ops.nbf.shade()
    scene.render.filepath = str(tmp_path / "still.exr")
    bpy.ops.render.render(write_still=True)
    still = envmap.read_exr(str(tmp_path / "still.exr"))
    assert np.abs(frame2 - still).mean() < 1e-3 * still.mean()
    assert np.abs(frame1 - frame2).mean() > 0.1 * still.mean()


@pytest.fixture
def viewport(monkeypatch):
    """The live pass as a viewport session runs it: timers are registered (background Blender never
    fires them, so the tests call the timer function themselves)."""
    import conftest

    live = conftest.extension_module().operators.live
    monkeypatch.setattr(live, "interactive", lambda: True)
    yield live
    import bpy

    if bpy.app.timers.is_registered(live.settled):
        bpy.app.timers.unregister(live.settled)
    live._PENDING.clear()
    for thread in list(live._BUILDS.values()) + list(live._FAST_BUILDS.values()):
        thread.join(timeout=60)
    live._BUILDS.clear()


def _settle(live, scene):
    """What the viewport's timer does once nothing has changed for SETTLE_S: it starts the worker
    thread where there is something to build, and shades at its next tick after the thread ends."""
    live.on_depsgraph_update(scene)
    if scene.name in live._PENDING:
        live._PENDING[scene.name] -= live.SETTLE_S
    result = live.settled()
    while live._BUILDS:
        for thread in list(live._BUILDS.values()):
            thread.join(timeout=60)
        result = live.settled()
    return result


def _glossy_shaded(bpy):
    """The plane, half of it GGX glossy at roughness 0.4 toward the scene camera, baked and shaded."""
    recv, _ = setup_scene(bpy, size=16, n=16)
    glossy_half(bpy, recv[0], roughness=0.4)
    bpy.ops.nbf.bake_transport()
    bpy.ops.nbf.shade()
    return recv, bpy.context.scene


def _move_camera(bpy, live, scene, location):
    """A camera move in the viewport, as the depsgraph handler sees it."""
    scene.camera.location = location
    bpy.context.view_layer.update()
    live.on_depsgraph_update(scene)


def _fast_light_built(live, scene, n=16):
    """What a viewport session has once the worker built the environment's interactive light (the
    first change after an environment is picked starts it): the drags after it shade at once."""
    live._fast_light(scene, n)
    for thread in list(live._FAST_BUILDS.values()):
        thread.join(timeout=60)
    assert live._fast_light(scene, n) is not None


def test_a_file_load_keeps_the_record_of_a_running_light_build(blender, viewport):
    """A load drops a running build's result, not its record: the next drag waits for it rather
    than starting a second build beside it (about a second of both cores each)."""
    import threading

    bpy, live = blender, viewport
    release = threading.Event()
    old = threading.Thread(target=release.wait, daemon=True)  # a build of the file before, still running
    old.start()
    live._FAST_BUILDS[("fast", "the old file's image", 16)] = old
    live.on_load()
    assert live._FAST_BUILDS == {("fast", "the old file's image", 16): old}
    setup_scene(bpy, size=16, n=16)
    scene = bpy.context.scene
    assert live._fast_light(scene, 16, defer=True) is None  # waits: one build at a time
    assert list(live._FAST_BUILDS.values()) == [old]
    release.set()
    old.join(timeout=10)
    assert live._fast_light(scene, 16, defer=True) is None  # now its own build starts
    built = [t for t in live._FAST_BUILDS.values() if t is not old]
    assert len(built) == 1
    built[0].join(timeout=60)
    assert live._fast_light(scene, 16, defer=True) is not None
    live.clear_caches()
    assert live._FAST_BUILDS == {}  # the finished ones go


@pytest.mark.parametrize("rotation", ["RESAMPLE", "NETWORK"])
def test_a_new_environment_s_interactive_light_is_built_by_a_worker_not_the_ui_thread(blender, viewport,
                                                                                     monkeypatch, rotation):
    import threading

    import conftest

    bpy, live = blender, viewport
    lightcode = conftest.extension_module().nbf_addon.lightcode
    setup_scene(bpy, size=16, n=16, rotation=(0.0, 0.0, 0.0))
    scene = bpy.context.scene
    scene.nbf.train_epochs = 2
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    scene.nbf["light_rotation"] = rotation  # no update callback: nothing built yet
    live.clear_caches()
    builders = []
    for module, name in ((live.envmap, "FastRotation"), (lightcode, "LightCode")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, functools.partial(
            lambda real, *a, **k: builders.append(threading.current_thread()) or real(*a, **k), real))
    before = pixels(bpy, "NBF_Plane").copy()
    count, deferred = live.STATS["reshades"], live.STATS["deferred"]
    scene.nbf.rotation = (0.4, 0.1, 2.5)  # the first drag under this environment
    assert live.STATS["reshades"] == count and live.STATS["deferred"] == deferred + 1
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before) and live._FAST_BUILDS
    assert _settle(live, scene) is None  # meanwhile the exact shade, built off the UI thread too
    for thread in list(live._FAST_BUILDS.values()):
        thread.join(timeout=60)
    assert builders and threading.main_thread() not in builders
    settled = pixels(bpy, "NBF_Plane").copy()
    assert not np.array_equal(settled, before) and live.STATS["reshades"] == count + 1
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), settled, rtol=1e-6, atol=1e-7)  # what Shade gives
    built = len(builders)
    scene.nbf.rotation = (0.6, 0.1, 2.0)  # the next drag rotates the built light, at once
    assert live.STATS["reshades"] == count + 2 and len(builders) == built
    assert not np.array_equal(pixels(bpy, "NBF_Plane"), settled)


def test_a_frame_change_under_a_new_environment_builds_its_light_in_place(live_scene, viewport):
    bpy, live = live_scene
    scene = bpy.context.scene
    live.clear_caches()
    before = pixels(bpy, "NBF_Plane").copy()
    count = live.STATS["reshades"]
    scene.nbf["rotation"] = (0.4, 0.1, 2.5)  # as an animated value is written
    live.on_frame_change(scene)  # playback, or a render a script runs: the light of this frame, now
    assert live.STATS["reshades"] == count + 1 and not live._FAST_BUILDS
    assert not np.array_equal(pixels(bpy, "NBF_Plane"), before)


def test_a_viewport_render_animation_frame_is_shaded_exactly(live_scene, viewport, monkeypatch):
    from types import SimpleNamespace as NS

    bpy, live = live_scene
    scene = bpy.context.scene
    # View > Viewport Render Animation runs no render job: it is the modal render.opengl
    assert not live.rendering()
    assert live.rendering(NS(windows=[NS(modal_operators=[]), NS(modal_operators=[NS(bl_idname="RENDER_OT_opengl")])]))
    assert not live.rendering(NS(windows=[NS(modal_operators=[NS(bl_idname="VIEW3D_OT_rotate")])]))
    monkeypatch.setattr(live, "rendering", lambda wm=None: True)  # one runs
    live._PENDING.clear()
    scene.nbf["rotation"] = (0.4, 0.1, 2.5)  # the frame's animated value, as the animation system writes it
    live.on_frame_change(scene)
    frame = pixels(bpy, "NBF_Plane").copy()
    assert scene.name not in live._PENDING  # nothing left to settle: the frame is exact already
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), frame, rtol=1e-6, atol=1e-7)


def test_a_render_a_script_starts_in_the_ui_is_shaded_exactly(live_scene, viewport):
    """bpy.ops.render.render() from a script runs no render job; its render handlers say it runs."""
    bpy, live = live_scene
    scene = bpy.context.scene
    live.on_render_init(scene)
    try:
        assert live.rendering()
        live._PENDING.clear()
        scene.nbf["rotation"] = (0.3, 0.2, 2.2)  # the frame's animated value
        live.on_frame_change(scene)
        frame = pixels(bpy, "NBF_Plane").copy()
        assert scene.name not in live._PENDING
    finally:
        live.on_render_end(scene)
    assert not live.rendering()
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), frame, rtol=1e-6, atol=1e-7)


def test_an_edited_environment_image_is_read_again_once_edits_stop(live_scene, viewport):
    from types import SimpleNamespace as NS

    bpy, live = live_scene
    scene = bpy.context.scene
    image = scene.nbf.env_image
    live._PENDING.clear()
    images_changed = NS(id_type_updated=lambda kind: kind == 'IMAGE', updates=[])
    live.on_depsgraph_update(scene, images_changed)  # another image: nothing to do
    assert scene.name not in live._PENDING
    image.colorspace_settings.name = 'Non-Color'  # the environment itself changed
    live.on_depsgraph_update(scene, images_changed)
    assert scene.name in live._PENDING
    live._PENDING.clear()
    live._LAST_KEY[scene.as_pointer()] = "shaded"
    # a paint stroke on an image already dirty keeps its state: the depsgraph names the image
    live.on_depsgraph_update(scene, NS(id_type_updated=lambda kind: kind == 'IMAGE', updates=[NS(id=image)]))
    assert scene.name in live._PENDING and scene.as_pointer() not in live._LAST_KEY


def test_one_shade_reads_the_environment_once_for_objects_that_share_a_resolution(blender, monkeypatch):
    import blender_scene
    import conftest
    from nbf_addon import scenes

    bpy = blender
    setup_scene(bpy)
    second = blender_scene.mesh_object(scenes.default_scene()[0][0])
    second.location.z = -2.0
    second.select_set(True)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ext = conftest.extension_module().operators
    reads = []
    real = ext.extract.environment_equirect
    monkeypatch.setattr(ext.extract, "environment_equirect", lambda image: reads.append(1) or real(image))
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert len(reads) == 1  # two objects, one read of the pixels
    reads.clear()
    ext.live._LAST_KEY.clear()
    ext.live.reshade(bpy.context.scene, exact=True)  # the exact live pass: once too
    assert len(reads) == 1


def test_a_worker_s_light_is_dropped_after_a_file_load_or_another_pick(live_scene, viewport):
    bpy, live = live_scene
    scene = bpy.context.scene
    live.clear_caches()
    scene.nbf.rotation = (0.4, 0.1, 2.5)  # deferred: a worker builds the light
    (thread,) = live._FAST_BUILDS.values()
    live._GENERATION[0] += 1  # a file loaded meanwhile (on_load's counter)
    thread.join(timeout=60)
    assert live._FAST == {}
    scene.nbf.rotation = (0.5, 0.1, 2.5)  # built again, and kept
    for thread in list(live._FAST_BUILDS.values()):
        thread.join(timeout=60)
    assert len(live._FAST) == 1
    live._FAST.clear()
    scene.nbf.rotation = (0.6, 0.1, 2.5)
    (thread,) = live._FAST_BUILDS.values()
    live._FAST_WANTED["fast"] = ("another environment",)  # picked while it builds
    thread.join(timeout=60)
    assert live._FAST == {}


def test_an_interactive_rotation_is_replaced_by_the_exact_shade_once_it_settles(live_scene, viewport):
    bpy, live = live_scene
    scene = bpy.context.scene
    _fast_light_built(live, scene)
    count = live.STATS["reshades"]
    scene.nbf.rotation = (0.4, 0.1, 2.5)  # a drag: the fast rotation of the light, at once
    assert live.STATS["reshades"] == count + 1 and bpy.app.timers.is_registered(live.settled)
    fast = pixels(bpy, "NBF_Plane").copy()
    assert live.settled() == 0.1 and live.STATS["reshades"] == count + 1  # not settled yet: checked again
    assert _settle(live, scene) is None  # settled: the exact shade, and the timer stops
    assert live.STATS["reshades"] == count + 2 and live._PENDING == {}
    settled = pixels(bpy, "NBF_Plane").copy()
    assert not np.array_equal(settled, fast)
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), settled, rtol=1e-6, atol=1e-7)  # what Shade gives


def test_decoded_sun_planes_are_built_by_the_worker_not_the_ui_thread(blender, viewport):
    import conftest

    bpy, live = blender, viewport
    shade_op = conftest.extension_module().operators.shade
    recv, _ = setup_scene(bpy, size=16, n=16, rotation=(0.3, -0.2, 1.1))
    scene = bpy.context.scene
    scene.nbf.sun_shadows = 'CELLS'  # the Sun Core, whose planes these are, integrates a sun in the map
    scene.nbf.train_epochs = 3
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'} and scene.nbf.method == 'NEURAL'
    _fast_light_built(live, scene)
    count = live.STATS["reshades"]
    scene.nbf.sun_visibility = 'DECODED'  # shaded at once, on the UI thread, without the planes
    assert live.STATS["reshades"] == count + 1
    terms, _ = shade_op.cached_neural_terms(recv[0])
    assert terms is not None and terms.sun_visibility == 'DECODED' and terms.planes_wanted()
    assert _settle(live, scene) is None  # the worker builds them; the exact shade then reads them
    assert not terms.planes_wanted() and live.STATS["reshades"] == count + 2
    settled = pixels(bpy, "NBF_Plane").copy()
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), settled, rtol=1e-6, atol=1e-7)  # what Shade gives


def test_glossy_highlights_follow_a_camera_once_it_stops(blender, viewport):
    bpy = blender
    live = viewport
    recv, scene = _glossy_shaded(bpy)
    live.on_depsgraph_update(scene)  # the camera as shaded
    before = pixels(bpy, "NBF_Plane").copy()
    count = live.STATS["reshades"]
    _move_camera(bpy, live, scene, (2.0, -3.0, 2.0))
    assert scene.name in live._PENDING and live.STATS["reshades"] == count  # waits for the camera to settle
    assert _settle(live, scene) is None
    assert live.STATS["reshades"] == count + 1 and live._PENDING == {}
    moved = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(moved, before)
    bpy.ops.nbf.shade()  # the exact shade toward the new camera is what the settled pass made
    assert np.allclose(pixels(bpy, "NBF_Plane"), moved, rtol=1e-6, atol=1e-7)
    live.on_depsgraph_update(scene)  # an update that leaves the camera where it was starts nothing
    assert live._PENDING == {}
    scene.nbf.follow_camera = False  # Follow Camera off: a move is ignored
    scene.camera.location = (0.0, -5.0, 3.0)
    bpy.context.view_layer.update()
    _settle(live, scene)
    assert live.STATS["reshades"] == count + 1


def test_the_settled_pass_builds_off_the_ui_thread_and_shades_at_the_next_tick(blender, viewport):
    bpy = blender
    live = viewport
    shade = sys.modules[live.__name__.rsplit(".", 1)[0] + ".shade"]
    recv, scene = _glossy_shaded(bpy)
    live.on_depsgraph_update(scene)
    before = pixels(bpy, "NBF_Plane").copy()
    old_camera = shade._GLOSSY["Plane"][0][1]
    # a rotation dragged after a camera move: the glossy shader of the old camera stands in
    _move_camera(bpy, live, scene, (2.0, -3.0, 2.0))
    _fast_light_built(live, scene)
    scene.nbf.rotation = (0.3, 0.0, 1.0)
    assert shade._GLOSSY["Plane"][0][1] == old_camera
    dragged = pixels(bpy, "NBF_Plane").copy()
    # settled: the first tick starts the worker and leaves the texture as it is
    live._PENDING[scene.name] -= live.SETTLE_S
    count = live.STATS["reshades"]
    assert live.settled() == 0.1 and scene.name in live._BUILDS
    assert live.STATS["reshades"] == count and np.array_equal(pixels(bpy, "NBF_Plane"), dragged)
    live._BUILDS[scene.name].join(timeout=60)
    built = shade._GLOSSY["Plane"]
    assert built[0][1] == shade.camera_position(scene) and built[1].matrix is not None  # by the worker
    assert live.settled() is None and live.STATS["reshades"] == count + 1 and live._BUILDS == {}
    settled = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(settled, dragged) and not np.allclose(settled, before)
    bpy.ops.nbf.shade()  # the exact shade toward the new camera under the new rotation
    assert np.allclose(pixels(bpy, "NBF_Plane"), settled, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("glossy", [False, True])
def test_a_dragged_budget_keeps_the_built_shader_and_the_worker_builds_the_new_one(blender, viewport, glossy):
    """A triple-product or SG shader takes seconds to build at 128^2 texels: each step of a Budget
    drag shades with the one built already, and the settled pass builds the new budget's off the
    UI thread, then shades with it as Shade does."""
    bpy, live = blender, viewport
    shade = sys.modules[live.__name__.rsplit(".", 1)[0] + ".shade"]
    if glossy:
        recv, scene = _glossy_shaded(bpy)
    else:
        recv, _ = setup_scene(bpy, size=16, n=16, rotation=(0.3, 0.0, 1.0))
        scene = bpy.context.scene
        bpy.ops.nbf.bake_transport()
        bpy.ops.nbf.shade()
    live.on_depsgraph_update(scene)
    _fast_light_built(live, scene)
    scene.nbf.budget = 64
    scene.nbf.method = 'HAAR'  # no HAAR shader yet: built in place
    _settle(live, scene)
    at_64 = pixels(bpy, "NBF_Plane").copy()
    slot = (shade.common.resolve(recv[0].nbf.bake_file), 'HAAR')
    built = (shade._GLOSSY["Plane"] if glossy else shade._SHADERS[slot])[1]
    count = live.STATS["reshades"]
    scene.nbf.budget = 16  # a drag: the 64-float shader stands in, nothing is built on the UI thread
    assert live.STATS["reshades"] == count + 1
    assert (shade._GLOSSY["Plane"] if glossy else shade._SHADERS[slot])[1] is built
    scene.nbf.budget = 17  # Haar keeps the same 8 coefficients of 16 and 17 floats
    assert _settle(live, scene) is None
    now = (shade._GLOSSY["Plane"] if glossy else shade._SHADERS[slot])[1]
    assert now is not built and (now.shader if glossy else now).floats_used == 16
    settled = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(settled, at_64)
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # the 16-float shader is cached: Shade reuses it
    assert (shade._GLOSSY["Plane"] if glossy else shade._SHADERS[slot])[1] is now
    assert np.allclose(pixels(bpy, "NBF_Plane"), settled, rtol=1e-6, atol=1e-7)


def test_a_change_during_the_build_waits_for_the_next_settle(blender, viewport):
    bpy = blender
    live = viewport
    recv, scene = _glossy_shaded(bpy)
    live.on_depsgraph_update(scene)
    _move_camera(bpy, live, scene, (2.0, -3.0, 2.0))
    live._PENDING[scene.name] -= live.SETTLE_S
    live.settled()
    thread = live._BUILDS[scene.name]
    scene.camera.location = (-1.0, -4.0, 2.5)  # moved again while the worker runs
    bpy.context.view_layer.update()
    live.on_depsgraph_update(scene)
    thread.join(timeout=60)
    live._PENDING[scene.name] = time.monotonic()  # the move was just now, however long the join took
    count = live.STATS["reshades"]
    live.settled()  # the build is stale and the change is recent: nothing is shaded
    assert live.STATS["reshades"] == count and scene.name in live._PENDING
    assert _settle(live, scene) is None and live.STATS["reshades"] == count + 1
    moved = pixels(bpy, "NBF_Plane").copy()
    bpy.ops.nbf.shade()
    assert np.allclose(pixels(bpy, "NBF_Plane"), moved, rtol=1e-6, atol=1e-7)


def test_playback_follows_an_animated_camera_and_a_lost_bake_is_reported(blender, viewport):
    bpy = blender
    live = viewport
    shade = sys.modules[live.__name__.rsplit(".", 1)[0] + ".shade"]
    recv, scene = _glossy_shaded(bpy)
    _fast_light_built(live, scene)
    # a frame of viewport playback with the camera moved: its highlights follow at once
    scene.camera.location = (2.0, -3.0, 2.0)
    bpy.context.view_layer.update()
    scene.nbf["rotation"] = (0.2, 0.1, 0.4)  # as an animated value is written: no update callback
    live.on_frame_change(scene)
    assert shade._GLOSSY["Plane"][0][1] == shade.camera_position(scene)
    # the bake file gone before the camera settles: the timer reports it and does not raise
    os.remove(bpy.path.abspath(recv[0].nbf.bake_file))
    shade._BAKES.clear()
    scene.camera.location = (1.0, -4.0, 2.0)
    bpy.context.view_layer.update()
    assert _settle(live, scene) is None
    assert "Live update skipped" in scene.nbf.last_report and "no bake" in scene.nbf.last_report


def test_a_neural_glossy_model_is_re_encoded_toward_a_settled_camera_by_the_worker(blender, viewport):
    from test_blender import _neural_setup

    bpy = blender
    live = viewport
    shade = sys.modules[live.__name__.rsplit(".", 1)[0] + ".shade"]
    _neural_setup(bpy, glossy=True)
    scene = bpy.context.scene
    scene.nbf.method = 'NEURAL'
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    live.on_depsgraph_update(scene)
    before = pixels(bpy, "NBF_Plane").copy()
    _move_camera(bpy, live, scene, (1.0, -4.0, 3.5))
    live._PENDING[scene.name] -= live.SETTLE_S
    live.settled()
    assert scene.name in live._BUILDS
    live._BUILDS[scene.name].join(timeout=60)
    assert shade._NEURAL[("Plane", "glossy")][0][3] == shade.camera_position(scene)  # re-encoded there
    assert live.settled() is None
    moved = pixels(bpy, "NBF_Plane").copy()
    assert not np.allclose(moved, before)
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.allclose(pixels(bpy, "NBF_Plane"), moved, rtol=1e-6, atol=1e-7)


def test_a_worker_result_never_replaces_a_newer_entry_nor_outlives_a_file_load(blender, viewport):
    live = viewport
    old, newer = ("key 1", "shader 1"), ("key 2", "shader 2")
    cache = {"Plane": old}
    generation = live._GENERATION[0]
    live._store(cache, "Plane", old, generation, lambda: ("key 3", "built"))
    assert cache["Plane"] == ("key 3", "built")  # the entry it planned against: replaced
    cache["Plane"] = newer  # the UI thread stored a newer one while the worker ran
    live._store(cache, "Plane", old, generation, lambda: ("key 4", "stale"))
    assert cache["Plane"] == newer
    live.on_load()  # a file load between the plan and the store
    cache.clear()
    live._store(cache, "Plane", None, generation, lambda: ("key 5", "stale"))
    assert cache == {} and live._GENERATION[0] == generation + 1


def test_a_diffuse_scene_ignores_camera_moves(live_scene, viewport):
    bpy, live = live_scene
    scene = bpy.context.scene
    scene_camera(bpy)
    live.on_depsgraph_update(scene)
    count, skipped = live.STATS["reshades"], live.STATS["skipped"]
    scene.camera.location = (3.0, 1.0, 2.0)
    bpy.context.view_layer.update()
    assert _settle(live, scene) is None
    assert live.STATS["reshades"] == count and live.STATS["skipped"] == skipped + 1
