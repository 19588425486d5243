"""Where NEURAL's glossy relight spends its time, part by part, beside HAAR_TPI's whole relight, on
the glossy sphere of `bench.equal_error_bench` (64^2 texels x 64^2 directions), in one process.

    .venv/bin/python benchmarks/relight_parts.py [--roughness 0.2] [--budgets 1536 2048 2560]
                                                [--out out/bench/relight_parts.json]

Issue #5 asks NEURAL to relight 10x faster than HAAR_TPI at equal error. This times each part of
`neural.NeuralShader.shade` alone, a warm median of 50, so that the parts that do not shrink with
the texels are seen: the light's projection on the 320 basis maps (fixed for any number of texels),
the dot products with the cached terms, the lobe cores and the sun core (16 GGX evaluations a
texel). Timing only: the light is a training HDRI (city), and nothing is fitted to what is timed.
The parts timed alone sum to less than the whole relight, which also reads them in sequence (their
caches evict each other) and joins the helper thread twice.
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nbf_addon import bases, bench, io, linalg, neural  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402
from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roughness", type=float, default=0.2)
    ap.add_argument("--budgets", type=int, nargs="+", default=[1536, 2048, 2560],
                    help="HAAR_TPI floats a texel to time (2048 matches NEURAL's error at r = 0.2 in make bench)")
    ap.add_argument("--epochs", type=int, default=120)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--out", default="out/bench/relight_parts.json")
    a = ap.parse_args()

    samples, tris = bench.default_scene_samples(64, "sphere")
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), 64, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, a.roughness, np.float32)).run()
    source = GlossyTransport(GlossyReferenceShader(bake, (0.5, -6.0, 4.0)))
    nn = neural.NeuralShader(source, neural.fit(source, "glossy", neural.FitConfig(epochs=a.epochs)))
    light = bench.evaluation_lights(64, 1, names=("city",))[0][2]

    def ms(fn):
        return round(bench.median_ms(fn, repeat=a.repeat), 4)

    sun = nn._sun_terms(light)
    code = nn.dense.project(nn.basis_t, light)
    lit = np.array(light, np.float32)
    lit[sun[0]] -= sun[1]
    out = nn.dense.dot(code)
    parts = {
        "brightest texels (the sun's directions)": ms(lambda: nn._sun_terms(light)),
        "projection on the basis maps": ms(lambda: nn.dense.project(nn.basis_t, light)),
        "the sun's share of the projection": ms(lambda: nn.basis_t[:, sun[0]] @ sun[1]),
        "dot products with the cached terms": ms(lambda: nn.dense.dot(code)),
        "lobe cores": ms(lambda: nn.core_radiance(lit)),
        "sun core": ms(lambda: nn.sun_radiance(*sun)),
        "albedo tint": ms(lambda: linalg.tinted(nn.source.albedo, out)),
    }
    whole = ms(lambda: nn.shade(light))
    tpi = {}
    for budget in a.budgets:
        shader = bases.HaarTPIShader(source, budget)
        tpi[str(shader.floats_used)] = ms(lambda: shader.shade(light))
    report = {"machine": bench.machine(), "texels": m, "facing": int(np.count_nonzero(source.facing)),
              "roughness": a.roughness, "basis_maps": int(nn.basis_t.shape[0]), "neural_parts_ms": parts,
              "neural_parts_sum_ms": round(sum(parts.values()), 4), "neural_relight_ms": whole,
              "haar_tpi_relight_ms": tpi}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    io.atomic_write_json(a.out, report)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
