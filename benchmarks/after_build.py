"""NEURAL's relight of the 256^2 glossy plane (32^2 directions, one epoch's model) call by call,
right after its terms are built, and again after a 0.25 s pause: how many relights it takes
to reach the steady time that `bench.median_ms` reports (2 untimed calls, then a median of 15).
One suspect is OpenBLAS: after a threaded product one of its threads spins until
OPENBLAS_THREAD_TIMEOUT (by default 2^28 cycles, about 0.1 s), holding one of the two cores
that the relight's parts run on (linalg.shared). The second command below leaves no thread
spinning.

    .venv/bin/python benchmarks/after_build.py
    OPENBLAS_THREAD_TIMEOUT=4 .venv/bin/python benchmarks/after_build.py

Prints JSON: each relight's ms, in order, from the end of the build and then after the pause.
"""
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402


def main() -> int:
    from nbf_addon import bench, neural
    from nbf_addon.bake import BakeJob
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport

    samples, tris = bench.default_scene_samples(256)
    m = len(samples.texel_index)
    bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), 32, glossy_tint=np.ones((m, 3), np.float32),
                   roughness=np.full(m, 0.4, np.float32)).run()
    light = bench.evaluation_lights(32, 1)[0][2]
    model = neural.fit(GlossyTransport(GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy",
                       neural.FitConfig(epochs=1, max_rows=4096))

    def run(count: int) -> list:
        times = []
        for _ in range(count):
            t0 = time.perf_counter()
            held.shade(light)
            times.append(round((time.perf_counter() - t0) * 1e3, 2))
        return times

    held = neural.NeuralShader(GlossyTransport(GlossyReferenceShader(bake, (0.51, -6.0, 4.0)), cache=False), model)
    held._sun._planes()  # the transposed bits, built once a bake, out of the way
    right_after = run(25)
    time.sleep(0.25)
    print(json.dumps({"OPENBLAS_THREAD_TIMEOUT": os.environ.get("OPENBLAS_THREAD_TIMEOUT"),
                      "right_after_the_build_ms": right_after, "after_a_pause_ms": run(25)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
