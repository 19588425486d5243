"""Compact lights traced at their true directions (nbf_addon/sun.py, docs/conventions.md *Sun*)."""
import numpy as np
import pytest

from nbf_addon import bake as core_bake
from nbf_addon import envmap, raster, scenes, sphere, sun
from nbf_addon.shade import ReferenceShader, relative_rmse


def _bake(receivers, occluders, size=32, n=16, receiver=True):
    mesh = receivers[0]
    samples = mesh.rasterize(size)
    albedo = np.full((len(samples.texel_index), 3), 0.8, np.float32)
    return core_bake.BakeJob(samples, scenes.all_triangles(receivers + occluders), albedo, n,
                             receiver=(mesh.uv, mesh.triangle_positions) if receiver else None).run()


@pytest.fixture(scope="module")
def plane_bake():
    return _bake(*scenes.default_scene())


def test_split_conserves_the_maps_energy():
    for equirect in (scenes.sun_sky(256), envmap.read_exr(envmap.bundled_hdri("city"))):
        rest, compact = sun.split(equirect, 32)
        assert len(compact) > 0
        total = envmap.equirect_integral(equirect)
        assert np.allclose(envmap.equirect_integral(rest) + compact.total, total, rtol=1e-6)
        assert (rest >= 0).all()
        # what is left of a sun pixel is at most the sun level: nothing bright stays in the cells
        lum = rest @ envmap.LUMINANCE
        level = sun.SUN_FACTOR * float((equirect @ envmap.LUMINANCE * envmap.row_solid_angles(
            *equirect.shape[:2])[:, None]).sum()) / (4 * np.pi)
        assert lum.max() <= level * 1.0001


def test_a_sunless_map_traces_nothing(plane_bake):
    sky = scenes.sun_sky(256, sun_radiance=1.0)  # the sun no brighter than the sky
    rest, compact = sun.split(sky, 16)
    assert len(compact) == 0 and compact.summary == ""
    assert np.array_equal(rest, sky)
    tracer = sun.SunTrace(plane_bake)
    rays = tracer.trace(compact, np.eye(3))
    assert tracer.last_rays == 0
    assert not tracer.diffuse(rays).any()


def test_a_one_pixel_sun_and_a_map_of_many_lights_are_bounded():
    one = np.full((64, 128, 3), 0.5, np.float32)
    one[20, 40] = 1e5
    _, compact = sun.split(one, 16)
    assert len(compact) == 1 and compact.lights == 1
    # a city at night: 3000 lamps (a pixel over 100 times the mean must be one of fewer than 1% of
    # the pixels, 5243 of a 1024 x 512 map)
    many = np.full((512, 1024, 3), 0.01, np.float32)
    rng = np.random.default_rng(3)
    many.reshape(-1, 3)[rng.choice(512 * 1024, 3000, replace=False)] = 50.0
    rest, compact = sun.split(many, 16)
    assert len(compact) <= sun.SUN_MAX_PIXELS
    assert any("brightest" in note for note in compact.notes)
    assert np.allclose(envmap.equirect_integral(rest) + compact.total, envmap.equirect_integral(many), rtol=1e-6)


def test_a_wide_bright_light_is_left_to_the_cells():
    """A softbox many direction cells wide is resolved by the cells: it is not traced."""
    a = np.full((128, 256, 3), 0.01, np.float32)
    a[20:60, 40:120] = 500.0  # about 0.9 sr
    _, compact = sun.split(a, 32)
    assert len(compact) == 0


def test_footprint_points_stay_on_their_triangle():
    mesh = scenes.torus()
    samples = mesh.rasterize(32)
    offsets, _ = sun._ray_strata(16)
    points, face = raster.footprint_points(samples.texel_index, 32, samples.triangle, mesh.uv,
                                           mesh.triangle_positions, offsets)
    tri = mesh.triangle_positions[samples.triangle]
    # each point is on its triangle's plane, inside it (barycentric coordinates >= 0)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d = points - tri[:, None, 0]
    assert np.abs(np.einsum("mkc,mc->mk", d, face)).max() < 1e-9
    g = np.stack([np.einsum("mc,mc->m", e1, e1), np.einsum("mc,mc->m", e1, e2), np.einsum("mc,mc->m", e2, e2)], 1)
    r1, r2 = np.einsum("mkc,mc->mk", d, e1), np.einsum("mkc,mc->mk", d, e2)
    det = g[:, 0] * g[:, 2] - g[:, 1] ** 2
    b1 = (g[:, None, 2] * r1 - g[:, None, 1] * r2) / det[:, None]
    b2 = (g[:, None, 0] * r2 - g[:, None, 1] * r1) / det[:, None]
    assert b1.min() > -1e-9 and b2.min() > -1e-9 and (b1 + b2).max() < 1 + 1e-9


def test_the_traced_sun_matches_brute_force_rays(plane_bake):
    """At a few texels: the sun's radiance equals sum_s E_s V_s max(0, n.w_s) / pi averaged over the
    texel's footprint, each visibility cast one ray at a time."""
    sky = scenes.sun_sky(256, sun_diameter_deg=4.0)
    _, compact = sun.split(sky, 16)
    rotation = sphere.euler_xyz_matrix((0.0, 0.0, 0.4))
    tracer = sun.SunTrace(plane_bake, rays=64)
    tracer._uneven = lambda state: np.ones(len(state), bool)  # every texel at its 64 rays
    traced = tracer.diffuse(tracer.trace(compact, rotation))
    occlusion = core_bake.make_occlusion(plane_bake.occluder_triangles)
    dirs = compact.world_directions(rotation)
    lit = plane_bake.normal @ dirs.T
    # texels in full sun, in full shadow and on the shadow's edge
    some = np.argsort(traced[:, 0])
    picks = np.concatenate([some[:2], some[-2:], some[np.searchsorted(traced[some, 0], traced[:, 0].max() / 2):][:3]])
    for t in picks:
        origins = tracer.origins[t, 4:]  # the fine pass's points, offset as the bake's rays are
        visible = np.array([[not occlusion.occluded(o[None].astype(np.float32), d[None].astype(np.float32))[0]
                             for d in dirs] for o in origins], float)  # (points, samples)
        brute = (visible * np.maximum(lit[t], 0)).mean(axis=0) @ compact.energy / np.pi
        assert np.allclose(traced[t], brute, rtol=0.08, atol=1e-3 * brute.max()), (t, traced[t], brute)


def test_rotations_that_agree_shade_alike(plane_bake):
    """A rotation of 2 pi, and a sun below the surface, give the equivalent rotation's result."""
    _, compact = sun.split(scenes.sun_sky(256), 16)
    tracer = sun.SunTrace(plane_bake)
    a = tracer.diffuse(tracer.trace(compact, sphere.euler_xyz_matrix((0.0, 0.0, 0.4))))
    b = tracer.diffuse(tracer.trace(compact, sphere.euler_xyz_matrix((0.0, 2 * np.pi, 0.4 + 2 * np.pi))))
    assert np.allclose(a, b, rtol=1e-5, atol=1e-6 * a.max())
    below = tracer.diffuse(tracer.trace(compact, sphere.euler_xyz_matrix((np.pi, 0.0, 0.0))))  # sun under the plane
    assert tracer.last_rays == 0 and not below.any()


def test_traced_sun_is_closer_to_a_fine_reference_than_the_cells(plane_bake):
    """At 16^2 directions the cells put a 1.5 degree sun's shadow far off; the traced sun lands
    within a few percent of a 64^2 bake that traces it too."""
    sky = scenes.sun_sky(256)
    rotation = sphere.euler_xyz_matrix((0.0, 0.0, 0.4))
    fine = _bake(*scenes.default_scene(), n=64)
    rest64, compact64 = sun.split(sky, 64)
    tracer64 = sun.SunTrace(fine)
    truth = (ReferenceShader(fine).shade(envmap.equirect_to_octahedral(rest64, 64, rotation))
             + fine.albedo * tracer64.diffuse(tracer64.trace(compact64, rotation)))
    cells = ReferenceShader(plane_bake).shade(envmap.equirect_to_octahedral(sky, 16, rotation))
    rest, compact = sun.split(sky, 16)
    tracer = sun.SunTrace(plane_bake)
    traced = (ReferenceShader(plane_bake).shade(envmap.equirect_to_octahedral(rest, 16, rotation))
              + plane_bake.albedo * tracer.diffuse(tracer.trace(compact, rotation)))
    assert relative_rmse(traced, truth) < 0.5 * relative_rmse(cells, truth)
    assert relative_rmse(traced, truth) < 0.03


def test_the_bake_file_keeps_what_the_sun_is_traced_against(plane_bake, tmp_path):
    path = str(tmp_path / "Plane.nbfbake.npz")
    plane_bake.save(path)
    back = core_bake.BakeResult.load(path)
    assert back.can_trace_sun
    for name in ("occluder_triangles", "receiver_positions", "receiver_uv", "texel_triangle"):
        assert np.array_equal(getattr(back, name), getattr(plane_bake, name))
    assert back.ray_offset == plane_bake.ray_offset
    old = _bake(*scenes.default_scene(), receiver=False)  # a bake made before they were stored
    old.save(path)
    assert not core_bake.BakeResult.load(path).can_trace_sun
    with pytest.raises(Exception, match="bake again"):
        sun.SunTrace(core_bake.BakeResult.load(path))


def test_the_split_keeps_suns_apart_from_glossy_energy_too(plane_bake):
    """The glossy part of the trace: a texel seen from behind reflects nothing, and the sun's
    highlight is finite for a mirror (the roughness floor)."""
    _, compact = sun.split(scenes.sun_sky(256), 16)
    tracer = sun.SunTrace(plane_bake)
    rays = tracer.trace(compact, sphere.euler_xyz_matrix((0.0, 0.0, 0.4)))
    rows = np.arange(plane_bake.n_texels)
    up = np.tile([0.0, 0.0, 1.0], (len(rows), 1))
    for roughness in (0.0, 0.3, 1.0):
        out = tracer.glossy(rays, rows, up, np.full(len(rows), roughness))
        assert np.isfinite(out).all() and out.max() > 0
    assert not tracer.glossy(rays, rows, -up, np.full(len(rows), 0.3)).any()


def test_the_suns_world_direction_follows_the_rotation_convention():
    """The traced sun arrives from where the exact resample puts the map's sun: the texel of world
    direction R^T q for a sun at map direction q (docs/conventions.md, *Rotation*)."""
    sky = scenes.sun_sky(512, sun_diameter_deg=1.0)
    _, compact = sun.split(sky, 32)
    for angles in [(0.3, -0.5, 1.2), (1.1, 0.2, -2.0)]:
        rotation = sphere.euler_xyz_matrix(angles)
        light = envmap.equirect_to_octahedral(sky, 32, rotation)
        brightest = int(np.argmax(light @ envmap.LUMINANCE))
        mean = (compact.world_directions(rotation) * compact.energy[:, :1]).sum(axis=0)
        assert int(sphere.direction_to_texel(mean / np.linalg.norm(mean), 32)) == brightest


def test_a_sun_on_a_cell_boundary_shades_as_its_neighbours(plane_bake):
    """The traced sun does not see the direction cells: a sun exactly on a cell's edge shades as a
    sun a hair to either side of it (within float rounding and the rays' own change)."""
    one = np.full((128, 256, 3), 0.2, np.float32)
    one[40, 100] = 2e4
    _, compact = sun.split(one, 16)
    q = compact.directions[0]
    # a rotation about z that puts the sun's azimuth on the octahedral map's u = 1/2 edge (x = 0 plane)
    azimuth = np.arctan2(q[1], q[0])
    results = []
    for eps in (-1e-7, 0.0, 1e-7):
        z = azimuth - np.pi / 2 + eps  # world direction R^T q: the azimuth less z
        rotation = sphere.euler_xyz_matrix((0.0, 0.0, z))
        d = compact.world_directions(rotation)[0]
        assert abs(d[0]) < 1e-6  # on the boundary between two octahedral cells
        tracer = sun.SunTrace(plane_bake)
        results.append(tracer.diffuse(tracer.trace(compact, rotation)))
    assert np.allclose(results[0], results[1], rtol=1e-4, atol=1e-5 * results[1].max())
    assert np.allclose(results[2], results[1], rtol=1e-4, atol=1e-5 * results[1].max())
