"""What share of its functions a NEURAL fit leaves unexplained, by receiver and roughness: the
figures behind neural.RESIDUAL_WARNING. No light is involved (fit residuals only).

    .venv/bin/python benchmarks/fit_residuals.py [--texture-size 64] [--direction-res 64]
"""
import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nbf_addon import bench, neural  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402
from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texture-size", type=int, default=64)
    ap.add_argument("--direction-res", type=int, default=64)
    a = ap.parse_args()
    for receiver, roughness in (("default", None), ("sphere", None), ("default", 0.4), ("sphere", 0.4),
                                ("sphere", 0.2)):
        samples, tris = bench.default_scene_samples(a.texture_size, receiver)
        m = len(samples.texel_index)
        if roughness is None:
            source = BakeJob(samples, tris, np.full((m, 3), 0.8, np.float32), a.direction_res).run()
            kind = "diffuse"
        else:
            bake = BakeJob(samples, tris, np.zeros((m, 3), np.float32), a.direction_res,
                           glossy_tint=np.ones((m, 3), np.float32), roughness=np.full(m, roughness, np.float32)).run()
            source, kind = GlossyTransport(GlossyReferenceShader(bake, (0.5, -6.0, 4.0))), "glossy"
        t0 = time.perf_counter()
        info = neural.fit(source, kind).info
        print(json.dumps({"receiver": receiver, "kind": kind, "roughness": roughness,
                          "fit_s": round(time.perf_counter() - t0, 1),
                          "pca_relative_residual": round(info["pca_relative_residual"], 4),
                          "relative_residual": round(info["relative_residual"], 4),
                          "warned": info["relative_residual"] > neural.RESIDUAL_WARNING}), flush=True)


if __name__ == "__main__":
    main()
