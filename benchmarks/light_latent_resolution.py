"""How much the light latent's resolution costs NEURAL's "rotate the encoded map" path, on the
training HDRIs only (city, courtyard, forest, interior, studio; 3 seeded rotations each, seed 7):

    .venv/bin/python benchmarks/light_latent_resolution.py [--centres 768 1536] [--kernel-widths 0.8] [--direction-res 64] [--fit-res 64]
        [--roughness 0.4] [--sun-factors 4] [--sun-fractions 0.01] [--out out/bench/light_latent.json]

For each number of centres (R in its initial form, the least-squares re-projection, built for that
many), the exact REFERENCE shading of a 64^2-texel sphere at 64^2 directions (--direction-res), diffuse and GGX glossy
at roughness 0.4 (--roughness) toward the benchmark camera, is compared under three lights:
- the exact rotated map (the reference);
- "blur": the rotated sky encoded directly on the centres and decoded, plus the exact rotated sun,
  which is what the latent's resolution alone loses;
- "R": LightCode.light, the latent rotated by R, which adds the re-projection on the fixed centres.
It also times LightCode.light (warm mean of 10). Settings of lightcode are chosen here, never on
the evaluation HDRIs.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nbf_addon import bench, datasets, envmap, io, lightcode as lc  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402
from nbf_addon.glossy import GlossyReferenceShader  # noqa: E402
from nbf_addon.shade import ReferenceShader, relative_rmse  # noqa: E402


def use_centres(count: int, width: float) -> None:
    lc.CENTRES, lc.KERNEL_WIDTH = count, width
    for f in (lc.centres, lc.centres32, lc.decoder_matrix, lc._gram, lc.encoder_matrix, lc.neighbours):
        f.cache_clear()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--centres", type=int, nargs="+", default=[lc.CENTRES])
    ap.add_argument("--kernel-widths", type=float, nargs="+", default=[lc.KERNEL_WIDTH],
                    help="the RBF kernel's sigma in centre spacings")
    ap.add_argument("--direction-res", type=int, default=64)
    ap.add_argument("--fit-res", type=int, default=lc.FIT_RES,
                    help="fit the sky at max(direction_res, this)^2 directions (lightcode.FIT_RES)")
    ap.add_argument("--roughness", type=float, default=0.4, help="the glossy sphere's GGX roughness")
    ap.add_argument("--sun-factors", type=float, nargs="+", default=[lc.SUN_FACTOR],
                    help="lightcode.SUN_FACTOR: a pixel above this many times the mean luminance gives its excess to the sun")
    ap.add_argument("--sun-fractions", type=float, nargs="+", default=[lc.SUN_MAX_FRACTION],
                    help="lightcode.SUN_MAX_FRACTION: the sun takes at most this share of the pixels")
    ap.add_argument("--out", default="out/bench/light_latent.json")
    a = ap.parse_args()
    n = a.direction_res
    lc.FIT_RES = a.fit_res
    samples, tris = bench.default_scene_samples(64, "sphere")
    m = len(samples.texel_index)
    glossy = BakeJob(samples, tris, np.zeros((m, 3), np.float32), n, glossy_tint=np.ones((m, 3), np.float32),
                     roughness=np.full(m, a.roughness, np.float32)).run()
    diffuse = BakeJob(samples, tris, np.full((m, 3), 0.8, np.float32), n).run()
    shaders = {"glossy": GlossyReferenceShader(glossy, (0.5, -6.0, 4.0)), "diffuse": ReferenceShader(diffuse)}
    rng = np.random.default_rng(7)
    images = {name: envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
              for name in envmap.TRAINING_HDRIS}
    rotations = {name: [datasets.random_rotation(rng) for _ in range(3)] for name in images}
    rows = []
    for count, width, factor, fraction in [(c, w, f, q) for c in a.centres for w in a.kernel_widths
                                           for f in a.sun_factors for q in a.sun_fractions]:
        use_centres(count, width)
        lc.SUN_FACTOR, lc.SUN_MAX_FRACTION = factor, fraction
        model = lc.RotationModel.initial()
        errors = {f"{kind}_{light}": [] for kind in shaders for light in ("blur", "r")}
        for name, img in images.items():
            code = lc.LightCode(img, n, model)
            sky, sun = lc.split(img)
            for r in rotations[name]:
                exact = envmap.equirect_to_octahedral(img, n, r)
                sky_r = envmap.equirect_to_octahedral(sky, n, r).astype(np.float64)
                scale = np.maximum(sky_r.mean(axis=0), 1e-30)
                fit = max(n, lc.FIT_RES)
                sky_fit = envmap.equirect_to_octahedral(sky, fit, r).astype(np.float64) / scale
                blur = (lc.decoder_matrix(n).astype(np.float64) @ lc.encode(sky_fit, fit)) * scale \
                    + envmap.equirect_to_octahedral(sun, n, r)
                via_r = code.light(r)
                for kind, shader in shaders.items():
                    ref = shader.shade(exact)
                    errors[f"{kind}_blur"].append(relative_rmse(shader.shade(blur.astype(np.float32)), ref))
                    errors[f"{kind}_r"].append(relative_rmse(shader.shade(via_r), ref))
        t0 = time.perf_counter()
        for _ in range(10):
            code.light(rotations[name][0])
        row = {"centres": count, "kernel_width": width, "sun_factor": factor, "sun_fraction": fraction,
               "roughness": a.roughness, "direction_res": n, "fit_res": max(n, a.fit_res), "light_ms": round((time.perf_counter() - t0) * 100, 2)}
        for key, values in errors.items():
            row[key + "_mean"], row[key + "_worst"] = float(np.mean(values)), float(np.max(values))
        rows.append(row)
        print(json.dumps(row), flush=True)
    io.atomic_write_json(a.out, {"machine": bench.machine(), "rows": rows})
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
