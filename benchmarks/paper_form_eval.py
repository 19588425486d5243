"""Held-out accuracy of a trained DPI model: the default scene under the evaluation HDRIs.

    .venv/bin/python benchmarks/paper_form_eval.py out/train/dpi32.safetensors [--texture-size 64]

The evaluation HDRIs (sunrise, sunset, night) are only measured here, never trained or tuned on.
Error: relative RMSE of the shaded texture against REFERENCE (the exact discrete integral) at the
model's map resolution, each HDRI at three seeded random rotations.
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from nbf_addon import datasets, envmap, scenes, shade, train  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402
from nbf_addon.networks import normalise  # noqa: E402


@torch.no_grad()
def neural_shade(model, bake, light):
    t, st = normalise(torch.as_tensor(bake.transport()))
    zt = model.encoder(t)
    out = np.empty((bake.n_texels, 3), np.float32)
    for c in range(3):
        fl, sl = normalise(torch.as_tensor(light[None, :, c]))
        zl = model.encoder(fl).expand(len(zt), -1, -1, -1)
        out[:, c] = (model.dpi(zl, zt) * st * sl).numpy()
    return bake.albedo * out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--texture-size", type=int, default=64)
    ap.add_argument("--out", default="out/bench/paper_form.json")
    a = ap.parse_args()
    model = train.load_checkpoint(a.model)[0].eval()
    n = model.n
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(a.texture_size)
    bake = BakeJob(s, scenes.all_triangles(receivers + occluders), np.full((len(s.texel_index), 3), 0.8, np.float32),
                   n).run()
    ref = shade.ReferenceShader(bake)
    rng = np.random.default_rng(2022)
    rows = []
    for name in envmap.EVALUATION_HDRIS:
        img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
        for _ in range(3):
            r = datasets.random_rotation(rng)
            light = envmap.equirect_to_octahedral(img, n, r)
            err = shade.relative_rmse(neural_shade(model, bake, light), ref.shade(light))
            rows.append({"env": name, "rotation_6d": r[:, :2].T.ravel().round(4).tolist(), "rel_rmse": err})
            print(f"{name}: relative RMSE {err:.4f}")
    summary = {"model": a.model, "n": n, "texture_size": a.texture_size, "rows": rows,
               "mean_rel_rmse": float(np.mean([r["rel_rmse"] for r in rows]))}
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(summary, f, indent=2)
    print(f"mean relative RMSE {summary['mean_rel_rmse']:.4f} -> {a.out}")


if __name__ == "__main__":
    main()
