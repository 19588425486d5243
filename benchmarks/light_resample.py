"""The exact light's cost: a full splat of the environment against Shade's rotated light.

Every Shade, frame change and render needs the environment resampled under the rotation. The
full splat (envmap.equirect_to_octahedral) weighs every sub-pixel; Shade builds an
envmap.FastRotation once per environment (a splat into a finer map) and then each rotation is a
gather with its brightest texels splatted exactly and its integral kept. This prints, per
direction resolution, both costs, the energy kept, and the difference each makes to a REFERENCE
shade of the default plane, with the sun in the map (Sun Shadows: Direction Cells) and taken out
of it (Traced).

    .venv/bin/python benchmarks/light_resample.py [--env city] [--directions 32 64 128] [--out out/bench]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from nbf_addon import envmap, io, scenes, sphere, sun  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402
from nbf_addon.shade import ReferenceShader, relative_rmse  # noqa: E402


def median_ms(fn, repeat=15):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def run(env: str = "city", directions=(32, 64, 128)) -> dict:
    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(env))).radiance
    receivers, occluders = scenes.default_scene()
    samples = receivers[0].rasterize(64)
    rng = np.random.default_rng(7)
    rotations = [sphere.euler_xyz_matrix(rng.uniform(-np.pi, np.pi, 3)) for _ in range(15)]
    rows = []
    for n in directions:
        bake = BakeJob(samples, scenes.all_triangles(receivers + occluders),
                       np.full((len(samples.texel_index), 3), 0.8, np.float32), n).run()
        reference = ReferenceShader(bake)
        for mode in ("CELLS", "TRACED"):
            radiance = equirect if mode == "CELLS" else sun.split(equirect, n)[0]
            splat_ms = median_ms(lambda: envmap.equirect_to_octahedral(radiance, n, rotations[0]), repeat=3)
            t0 = time.perf_counter()
            fast = envmap.FastRotation(radiance, n, preserve_energy=True)
            build_s = time.perf_counter() - t0
            fast.light(rotations[0])  # warm
            it = iter(rotations * 2)
            light_ms = median_ms(lambda: fast.light(next(it)))
            errors, kept = [], []
            for r in rotations[:4]:
                exact = envmap.equirect_to_octahedral(radiance, n, r)
                light = fast.light(r)
                kept.append(envmap.octahedral_integral(light, n) / envmap.equirect_integral(radiance))
                errors.append(relative_rmse(reference.shade(light), reference.shade(exact)))
            rows.append({"direction_res": n, "sun_shadows": mode, "splat_ms": splat_ms, "build_s": build_s,
                         "light_ms": light_ms, "energy_kept_min": float(np.min(kept)),
                         "energy_kept_max": float(np.max(kept)), "shade_error_max": float(np.max(errors))})
            print(markdown({"env": env, "shape": equirect.shape, "rows": rows[-1:]}).splitlines()[-1], flush=True)
    return {"env": env, "shape": list(equirect.shape), "rows": rows}


def markdown(result: dict) -> str:
    h, w = result["shape"][:2]
    lines = [f"## Shade's light against the full splat ({result['env']}, {w} x {h})", "",
             "| directions | Sun Shadows | full splat ms | build s (once) | rotated light ms | energy kept | "
             "REFERENCE shade vs the splat's |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        lines.append(f"| {r['direction_res']}² | {r['sun_shadows']} | {r['splat_ms']:.0f} | {r['build_s']:.2f} | "
                     f"{r['light_ms']:.1f} | {r['energy_kept_min']:.6f}–{r['energy_kept_max']:.6f} | "
                     f"{100 * r['shade_error_max']:.2f}% |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="city", help="a bundled HDRI (1024 x 512)")
    p.add_argument("--directions", nargs="+", type=int, default=[32, 64, 128])
    p.add_argument("--out", default="out/bench")
    a = p.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    result = run(a.env, a.directions)
    io.atomic_write_json(os.path.join(a.out, "light_resample.json"), result)
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
