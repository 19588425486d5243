"""Experiment: a rotation network R on NEURAL's light code, against projecting the rotated map.

    .venv/bin/python benchmarks/rotation_code_experiment.py 64 32 3000   # texture size, direction_res, steps

NEURAL's light code is c = [U, Phi]^T L / mean(L), per channel (320 floats). R is an MLP
(c, 6D rotation) -> c + delta, trained on the training HDRIs under random rotations, with a loss
weighted by the texels' cached coefficients (the mean squared shading error). It is measured on
the evaluation HDRIs against the exact path (the rotated map, projected). docs/neural-status.md
reports the outcome. This is a measurement, not a product path.
"""
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from nbf_addon import bench, datasets, envmap, neural, shade, sphere  # noqa: E402
from nbf_addon.bake import BakeJob
torch.set_num_threads(2); torch.manual_seed(0)
TS, N, STEPS = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
samples, tris = bench.default_scene_samples(TS, "default")
bake = BakeJob(samples, tris, np.full((len(samples.texel_index),3),0.8,np.float32), N).run()
model = neural.fit(bake, config=neural.FitConfig(epochs=30))
sh = neural.NeuralShader(bake, model)
B = torch.tensor(sh.basis)                  # (D, F)
C = sh.coeffs.astype(np.float64); G = torch.tensor(C.T @ C / len(C), dtype=torch.float32)  # texel covariance
F = B.shape[1]
rng = np.random.default_rng(0)
t0 = time.time(); pool = datasets.random_lights(N, 256, rng); print("pool", time.time()-t0, flush=True)
def code(maps):  # (b, D) -> (b, F), normalised by mean
    s = maps.mean(1, keepdims=True) + 1e-12
    return (torch.tensor(maps / s, dtype=torch.float32) @ B) / N  # /N keeps it O(1)
H = 1024
net = torch.nn.Sequential(torch.nn.Linear(F + 6, H), torch.nn.SiLU(), torch.nn.Linear(H, H), torch.nn.SiLU(),
                          torch.nn.Linear(H, H), torch.nn.SiLU(), torch.nn.Linear(H, F))
opt = torch.optim.Adam(net.parameters(), lr=3e-4, betas=(0.5, 0.999))
d = sphere.texel_directions(N).astype(np.float64)
def batch(bs):
    idx = rng.integers(len(pool), size=bs); rots = [datasets.random_rotation(rng) for _ in range(bs)]
    src = pool[idx]
    dst = np.stack([src[i][sphere.direction_to_texel(d @ r.T, N)] for i, r in enumerate(rots)])
    s = src.mean(1, keepdims=True) + 1e-12
    return code(src), torch.tensor(dst / s, dtype=torch.float32) @ B / N, torch.tensor(np.stack([np.concatenate([r[:, 0], r[:, 1]]) for r in rots]), dtype=torch.float32)
t0 = time.time()
for step in range(STEPS):
    x, y, r6 = batch(64)
    pred = x + net(torch.cat([x, r6], 1))
    e = pred - y
    loss = ((e @ G) * e).sum(1).mean() / ((y @ G) * y).sum(1).mean()
    opt.zero_grad(); loss.backward(); opt.step()
    if step % 500 == 0: print(step, float(loss.detach()), f"{time.time()-t0:.0f}s", flush=True)
print("train s", time.time()-t0)
# eval on evaluation HDRIs: exact rotated map projection vs R(code(unrotated), rot), same nearest-texel rotation
ref_sh = shade.ReferenceShader(bake)
rng2 = np.random.default_rng(2022); out = []
for name in envmap.EVALUATION_HDRIS:
    img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance
    base = envmap.equirect_to_octahedral(img, N)
    for k in range(3):
        R = datasets.random_rotation(rng2)
        rot = envmap.equirect_to_octahedral(img, N, R)
        ref = ref_sh.shade(rot)
        direct = sh.shade(rot)
        s = base.mean(0, keepdims=True)
        with torch.no_grad():
            cs = []
            for c in range(3):
                x = code(base[None, :, c])
                cs.append((x + net(torch.cat([x, torch.tensor(np.concatenate([R[:, 0], R[:, 1]])[None], dtype=torch.float32)], 1)))[0].numpy() * N * s[0, c])
        light_code = np.stack(cs, 1)  # (F, 3) ~ B^T rot
        viaR = bake.albedo * (sh.coeffs @ light_code)
        out.append((name, shade.relative_rmse(direct, ref), shade.relative_rmse(viaR, ref)))
        print(name, k, "encode rotated %.4f  via R %.4f" % out[-1][1:], flush=True)
print("mean encode %.4f R %.4f" % (np.mean([o[1] for o in out]), np.mean([o[2] for o in out])))
