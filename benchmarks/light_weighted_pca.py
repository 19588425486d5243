"""Plain PCA against light-weighted PCA of the default scene's transport, on the evaluation HDRIs.

    .venv/bin/python benchmarks/light_weighted_pca.py

Light-weighted PCA whitens with the covariance C of per-light normalised training lights (the
five training HDRIs under 300 random rotations) and keeps the K leading singular vectors of
T C^1/2. The evaluation HDRIs are only measured: relative RMSE of the shaded texture for sunrise,
sunset and night at three random rotations each (64² texels, 64² directions, K = 192).
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nbf_addon import datasets, envmap, scenes  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402

N, SIZE, K = 64, 64, 192


def main():
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(SIZE)
    bake = BakeJob(s, scenes.all_triangles(receivers + occluders), np.full((len(s.texel_index), 3), 0.8, np.float32),
                   N).run()
    t = bake.transport().astype(np.float64)
    rng = np.random.default_rng(0)
    train = []
    for i in range(300):
        light = datasets.light_map(N, envmap.TRAINING_HDRIS[i % 5], datasets.random_rotation(rng),
                                   channel=int(rng.integers(3)))
        train.append(light / np.linalg.norm(light))
    train = np.array(train)
    cov = train.T @ train / len(train)
    evals = []
    for name in envmap.EVALUATION_HDRIS:
        img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
        evals += [(name, envmap.equirect_to_octahedral(img, N, datasets.random_rotation(rng)).astype(np.float64))
                  for _ in range(3)]

    def errors(t_hat):
        return [float(np.sqrt(((t_hat @ light - t @ light) ** 2).sum() / ((t @ light) ** 2).sum()))
                for _, light in evals]

    basis = np.linalg.svd(t, full_matrices=False)[2][:K].T
    w, v = np.linalg.eigh(cov)
    w = np.clip(w, 1e-12 * w.max(), None)
    root, inv_root = v @ np.diag(np.sqrt(w)) @ v.T, v @ np.diag(1 / np.sqrt(w)) @ v.T
    weighted = np.linalg.svd(t @ root, full_matrices=False)[2][:K].T
    print("env       PCA     light-weighted PCA")
    for (name, _), a, b in zip(evals, errors(t @ basis @ basis.T), errors(t @ root @ weighted @ weighted.T @ inv_root)):
        print(f"{name:8s} {100 * a:5.2f}%  {100 * b:5.2f}%")


if __name__ == "__main__":
    main()
