"""NEURAL inference across the HDR range, in fp32, fp16 and bf16 (docs/robustness.md)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

pytest.importorskip("torch")

from nbf_addon import datasets, envmap, neural, scenes, shade  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402

_CACHE = {}


def _shader():
    if "shader" not in _CACHE:
        rec, occ = scenes.default_scene()
        s = rec[0].rasterize(24)
        bake = BakeJob(s, scenes.all_triangles(rec + occ), np.full((len(s.texel_index), 3), 0.8, np.float32), 32).run()
        model = neural.fit(bake, config=neural.FitConfig(epochs=3, hidden=64, features=16))
        _CACHE["shader"] = neural.NeuralShader(bake, model)
        # a bundled HDRI with a real sun (sunrise: 3.5e4 in its texels), at a fixed rotation; the
        # 32^2 resample spreads the sun over one texel, so its peak is put back at full strength
        img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("sunrise"))).radiance
        light = envmap.equirect_to_octahedral(img, 32, datasets.random_rotation(np.random.default_rng(4)))
        light[np.unravel_index(np.argmax(light), light.shape)[0]] = img.reshape(-1, 3)[np.argmax(img.max(axis=2))]
        _CACHE["light"] = light
    return _CACHE["shader"], _CACHE["light"]


@settings(max_examples=25, deadline=None)
@given(exponent=st.floats(-6.0, 6.0), precision=st.sampled_from(["float16", "bfloat16"]))
def test_half_precision_inference_is_finite_and_bounded_from_1e_minus6_to_1e6(exponent, precision):
    shader, light = _shader()
    scaled = light / np.float32(light.max()) * np.float32(10.0 ** exponent)  # peak radiance 10^exponent
    exact = shader.shade(scaled)
    half = shader.shade(scaled, np.float16 if precision == "float16" else "bfloat16")
    assert np.all(np.isfinite(exact)) and np.all(np.isfinite(half))
    # fp16 keeps 11 significant bits, bf16 8: measured 0.04% and 0.3%, bounded here at 10x that
    assert shade.relative_rmse(half, exact) < (0.005 if precision == "float16" else 0.03)


@pytest.mark.parametrize("sun_core", [0, neural.SUN_CORE])
def test_a_sun_below_the_horizon_leaves_the_sky_to_half_precision(sun_core):
    """A 3.5e4 sun below the plane's horizon over a sky whose peak is 1e-3 (7.5 decades): it lights
    nothing, yet its share of the light's code is large. Kept apart from the sky's code in half
    precision, the sky's survives (summed into one code, fp16 shaded every texel black)."""
    from nbf_addon import sphere

    bake, model = _small()
    shader = neural.NeuralShader(bake, model, sun_core=sun_core)
    sky = envmap.equirect_to_octahedral(datasets._small_equirect("city"), 16,
                                        datasets.random_rotation(np.random.default_rng(1)))
    dim = sky / np.float32(sky.max()) * np.float32(1e-3)
    dim[sphere.direction_to_texel(np.array([[0.31, 0.21, -0.93]]), 16)[0]] = np.float32(3.5e4)
    exact = shader.shade(dim)
    assert shade.relative_rmse(exact, shade.ReferenceShader(bake).shade(dim)) < 0.1
    for precision, bound in ((np.float16, 0.01), ("bfloat16", 0.03)):
        half = shader.shade(dim, precision)
        assert np.all(np.isfinite(half)) and shade.relative_rmse(half, exact) < bound


@pytest.mark.parametrize("network_rotation", [False, True])
def test_fp32_keeps_a_dim_sky_in_the_shadows_of_a_sun_nine_decades_brighter(network_rotation):
    """A 1e6 sun over a sky whose peak is 1e-3: the texels the sun does not reach are lit by the
    sky alone. The sun core leaves the light before the projection (also R's light, off its sun's
    splat), so float32 keeps the sky's share there; projected whole and subtracted after, the
    sun's rounding swallowed it (267% error on those texels)."""
    from nbf_addon import lightcode, sphere

    bake, model = _small()
    shader = neural.NeuralShader(bake, model)
    reference = shade.ReferenceShader(bake)
    sky = datasets._small_equirect("city")
    dim = sky / np.float32(sky.max()) * np.float32(1e-3)
    up = np.array([[0.31, 0.21, 0.93]])  # above the plane, behind the occluders for some texels
    if network_rotation:  # R's light: the sun a pixel of the equirect map, which R's light splats
        h, w = dim.shape[:2]
        u, v = sphere.direction_to_equirect(up[0])
        dim[min(h - 1, int((1.0 - v) * h)), min(w - 1, int(u * w))] = np.float32(1e6)  # row 0 at the top
        light = lightcode.LightCode(dim, 16).rotated(np.eye(3))
        sun = np.asarray(light.sun)
        lit_by_sun = reference.shade(sun / max(float(sun.max()), 1e-30))[:, 0] > 0
        exact = reference.shade(np.asarray(light))
    else:
        light = envmap.equirect_to_octahedral(dim, 16, datasets.random_rotation(np.random.default_rng(1)))
        texel = sphere.direction_to_texel(up, 16)[0]
        light[texel] = np.float32(1e6)
        probe = np.zeros_like(light)
        probe[texel] = 1.0
        lit_by_sun = reference.shade(probe)[:, 0] > 0
        exact = reference.shade(light)
    shadowed = ~lit_by_sun
    assert shadowed.sum() > 0 and lit_by_sun.sum() > 0
    out = shader.shade(light)
    assert shade.relative_rmse(out[shadowed], exact[shadowed]) < 0.1


def _small():
    if "small" not in _CACHE:
        rec, occ = scenes.default_scene()
        s = rec[0].rasterize(16)
        bake = BakeJob(s, scenes.all_triangles(rec + occ), np.full((len(s.texel_index), 3), 0.8, np.float32), 16).run()
        _CACHE["small"] = bake, neural.fit(bake, config=neural.FitConfig(epochs=3, hidden=32, features=8, base=False))
    return _CACHE["small"]


def test_the_bundled_sun_at_full_strength_in_every_precision():
    shader, light = _shader()
    assert light.max() > 3e4  # sunrise's sun at full strength
    exact = shader.shade(light)
    for precision in (np.float16, "bfloat16"):
        out = shader.shade(light, precision)
        assert np.all(np.isfinite(out)) and shade.relative_rmse(out, exact) < 0.03


def test_denormal_texels_neither_poison_nor_shift_the_result():
    shader, light = _shader()
    mixed = light.copy()
    dark = mixed < np.median(mixed)
    mixed[dark] = np.float32(1e-41)  # fp32 subnormals beside a 3.5e4 sun
    zeroed = np.where(dark, np.float32(0), mixed)
    for precision in (np.float32, np.float16, "bfloat16"):
        out, ref = shader.shade(mixed, precision), shader.shade(zeroed, precision)
        assert np.all(np.isfinite(out)) and shade.relative_rmse(out, ref) < 1e-4
    # a light made only of subnormals shades to (near) black, never to NaN or Inf
    tiny = (light / light.max() * np.float32(1e-40)).astype(np.float32)
    for precision in (np.float32, np.float16, "bfloat16"):
        out = shader.shade(tiny, precision)
        assert np.all(np.isfinite(out)) and np.abs(out).max() < 1e-36


@settings(max_examples=25, deadline=None)
@given(sun=st.floats(0.0, 6.0), sky=st.floats(-6.0, 0.0), up=st.booleans(),
       precision=st.sampled_from(["float16", "bfloat16"]))
def test_a_sun_and_a_sky_up_to_twelve_decades_apart(sun, sky, up, precision):
    """A one-texel sun of 10^sun over a sky whose peak is 10^sky, up to twelve decades apart,
    overhead or below the plane's horizon, where only the sky lights it."""
    from nbf_addon import sphere

    shader, light = _shader()
    n = int(round(np.sqrt(len(light))))
    texel = sphere.direction_to_texel(np.array([[0.0, 0.0, 1.0 if up else -1.0]]), n)[0]
    mixed = light / np.float32(light.max()) * np.float32(10.0 ** sky)
    mixed[texel] = np.float32(10.0 ** sun)
    exact = shader.shade(mixed)
    half = shader.shade(mixed, np.float16 if precision == "float16" else "bfloat16")
    assert np.all(np.isfinite(half))
    assert shade.relative_rmse(half, exact) < (0.01 if precision == "float16" else 0.03)


def _glossy():
    """The default plane as a GGX Glossy BSDF (roughness 0.3) toward the benchmark camera: its
    exact TPI and NEURAL with the default sun core."""
    if "glossy" not in _CACHE:
        from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport

        rec, occ = scenes.default_scene()
        s = rec[0].rasterize(24)
        m = len(s.texel_index)
        bake = BakeJob(s, scenes.all_triangles(rec + occ), np.zeros((m, 3), np.float32), 32,
                       glossy_tint=np.full((m, 3), 0.9, np.float32), roughness=np.full(m, 0.3, np.float32)).run()
        exact = GlossyReferenceShader(bake, (0.5, -6.0, 4.0))
        source = GlossyTransport(exact)
        model = neural.fit(source, "glossy", neural.FitConfig(epochs=3, hidden=32, features=16, glossy_core=8))
        _CACHE["glossy"] = exact, neural.NeuralShader(source, model)
    return _CACHE["glossy"]


@pytest.mark.parametrize("precision", [np.float32, np.float16, "bfloat16"])
@pytest.mark.parametrize("place", ["below the horizon", "the lowest above it", "high"])
@pytest.mark.parametrize("visibility", neural.SUN_VISIBILITY)
def test_a_glossy_sun_at_full_strength_from_below_to_above_the_horizon(precision, place, visibility):
    """A 3.5e4 sun in one map texel over a dim sky, on the side the camera's reflection points to
    (+y): the highest texel below the plane's horizon, the lowest above it (7 degrees up at 32^2),
    or high. GGX at grazing angles, the sun core and half precision stay finite and follow the
    exact TPI, with the sun core's visibility from the bits or read off the decoded latent.
    Relative RMSE measured: 1.9e-4 with the sun below the horizon (the sky through the network;
    5.8e-4 in bf16), 1e-7 to 4e-7 with it above (the sun core's; the decoded visibility snaps to
    the bits' on every texel here)."""
    import copy

    from nbf_addon import sphere

    exact, shader = _glossy()
    shader = copy.copy(shader)
    shader.sun_visibility = visibility
    n = exact.n
    dirs = sphere.texel_directions(n)
    side = np.nonzero(dirs[:, 1] > np.abs(dirs[:, 0]))[0]  # toward +y
    z = dirs[side, 2]
    texel = {"below the horizon": side[np.argmax(np.where(z <= 0, z, -2.0))],
             "the lowest above it": side[np.argmin(np.where(z > 0, z - 1e-3 * dirs[side, 1], 2.0))],
             "high": side[np.argmin(np.abs(z - 0.5))]}[place]
    light = np.full((n * n, 3), 0.02, np.float32)
    light[texel] = 3.5e4
    ref = exact.shade(light)[exact.active]
    out = shader.shade(light, precision)
    assert np.all(np.isfinite(out)) and out.min() > -1e-3 * np.abs(ref).max()
    bound = 6e-3 if precision == "bfloat16" else 2e-3  # about 10x the measured
    assert shade.relative_rmse(out, ref) < (bound if dirs[texel, 2] <= 0 else 5e-6)
