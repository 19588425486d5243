"""NEURAL's sun core three ways on one shader, timed in turn in one process: its visibility from
the bake's bits (BITS, the default), decoded off the latent through the planes worked out once a
shader (DECODED, `NeuralShader.decoded_planes`), and decoded at the sun's directions alone at
every relight (DECODED before the planes are built, as the viewport's UI thread relights until
its worker has built them).

    .venv/bin/python benchmarks/sun_visibility.py [--texture-size 256] [--directions 32 64] [--rounds 4]

The default plane at 256^2 texels, NEURAL fitted for one epoch (its relight cost does not depend
on the weights), lit by *city* under `bench.live_bench`'s rotation. It first checks that the
planes give the radiance the decoded values at the sun give, bit for bit, then prints the time
to build the planes and, for each form, the median over rounds of warm medians of 15 (ms); the
forms alternate, their order flipped every round.
"""
import argparse
import copy
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from nbf_addon import bench, envmap, neural, sphere  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texture-size", type=int, default=256)
    ap.add_argument("--directions", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args()
    equirect = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("city"))).radiance
    rot = sphere.euler_xyz_matrix((0.4, -0.3, 1.2))
    for n in a.directions:
        _, result = bench.bake_once(a.texture_size, n, threads=2)
        light = envmap.FastRotation(equirect, n).light(rot)
        bits = neural.NeuralShader(result, neural.fit(result, config=neural.FitConfig(epochs=1, max_rows=4096)))
        direct = copy.copy(bits)
        direct.sun_visibility, direct.lazy_planes = "DECODED", False
        direct._derived = {}  # its own, which never holds the planes
        planes = copy.copy(bits)
        planes.sun_visibility = "DECODED"
        want = direct.shade(light)
        start = time.perf_counter()
        planes.decoded_planes()
        build_s = time.perf_counter() - start
        if not np.array_equal(planes.shade(light), want):
            raise SystemExit("the planes do not give what the decoded values at the sun give")
        forms = {"bits": bits, "decoded, planes": planes, "decoded at the sun alone": direct}
        times = {name: [] for name in forms}
        for i in range(a.rounds):
            for name in (list(forms) if i % 2 == 0 else list(forms)[::-1]):
                times[name].append(bench.median_ms(lambda: forms[name].shade(light), repeat=15))
        print(json.dumps({"texture_size": a.texture_size, "direction_res": n, "planes_build_s": round(build_s, 3),
                          **{f"{name} ms": round(statistics.median(t), 2) for name, t in times.items()}}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
