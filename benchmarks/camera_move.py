"""NEURAL's re-shade after a camera move, timed alone, for comparing two checkouts in one machine
state: the glossy texels' rows toward the moved camera, their lobe cores, latents and terms, and
the shade (what `bench.view_change_bench` times as NEURAL_ms).

    .venv/bin/python benchmarks/camera_move.py [--scene default|sphere] [--save A.npy] [--compare B.npy]

Run it in a checkout of each commit, alternating, with the same arguments. The fit is one seeded
epoch (the cost does not depend on the weights), so both checkouts shade the same texture when
their code agrees: --save keeps this run's texture and --compare prints its relative RMSE against
another run's.
"""
import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("default", "sphere"), default="default")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--save", help="write the last shaded texture here (.npy)")
    ap.add_argument("--compare", help="a texture another run saved: print the relative RMSE against it")
    a = ap.parse_args()
    from nbf_addon import bench, neural
    from nbf_addon.bake import BakeJob
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport

    samples, tris = bench.default_scene_samples(a.size, a.scene)
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), a.n, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, 0.4, np.float32)).run()
    light = bench.evaluation_lights(a.n, 1)[0][2]
    model = neural.fit(GlossyTransport(GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy",
                       neural.FitConfig(epochs=1, max_rows=4096))
    cams = iter([(0.5 + 0.01 * i, -6.0, 4.0) for i in range(100)])
    shaded = {}

    def move():
        shader = neural.NeuralShader(GlossyTransport(GlossyReferenceShader(bake, next(cams)), cache=False), model)
        shaded["image"] = shader.shade(light)

    print(f"{a.scene} {a.size}^2, {a.n}^2 directions: NEURAL camera move "
          f"{bench.median_ms(move, repeat=5, warmup=1):.0f} ms (median of 5)")
    if a.save:
        np.save(a.save, shaded["image"])
    if a.compare:
        other = np.load(a.compare)
        print(f"relative RMSE against {a.compare}: {bench.relative_rmse(shaded['image'], other):.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
