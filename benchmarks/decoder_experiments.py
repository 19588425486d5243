"""Three attempts at the diffuse worst rotation (issue #3's DPI <= 3%), none shipped: what each
does to NEURAL's error on the training HDRIs (never the evaluation ones), at 128^2 texels and
64^2 directions. Each prints the mean and worst relative RMSE over the 15 training lights.

    .venv/bin/python benchmarks/decoder_experiments.py refine [--scene default] [--steps 100]
    .venv/bin/python benchmarks/decoder_experiments.py position [--octaves 6]
    .venv/bin/python benchmarks/decoder_experiments.py corrections

- refine: after the fit, each texel's latent optimised against the frozen decoder (Adam on
  |T - D(z)|^2, in the 320-dimensional span [U, Phi]), instead of the PCA projection.
- position: the decoder's MLP also sees the texel's position (sin and cos at `--octaves`
  frequencies, 0: the shipped form), which costs no storage.
- corrections: PCA-320 (the span NEURAL's decoder reaches) plus, per texel, its k largest
  residual entries kept exactly, as a lobe core is; no fit.
"""
import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from nbf_addon import bases, bench, envmap, neural, sphere  # noqa: E402
from nbf_addon.shade import relative_rmse  # noqa: E402

import neural_eval  # noqa: E402


def errors(shade, lights, refs):
    e = [relative_rmse(shade(light), ref) for (_, _, light), ref in zip(lights, refs)]
    return round(100 * float(np.mean(e)), 3), round(100 * float(np.max(e)), 3)


def refine(source, lights, refs, steps):
    import torch

    model = neural.fit(source, "diffuse")
    rows = source.transport(0, source.n_texels).astype(np.float32)
    z0 = rows @ model.basis
    base = errors(neural.NeuralShader(source, model, latents=z0).shade, lights, refs)
    span = torch.from_numpy(np.concatenate([model.basis, model.phi], axis=1))
    gram = span.T @ span
    t = torch.from_numpy(rows)
    b, c = t @ span, (t ** 2).sum(1)
    layers = [(torch.from_numpy(w), torch.from_numpy(v)) for w, v in model.layers]
    zscale = torch.from_numpy(model.zscale)

    def h(z):
        x = z / zscale
        for w, v in layers[:-1]:
            x = torch.sin(model.w0 * (x @ w.T + v))
        return x @ layers[-1][0].T + layers[-1][1]

    z = torch.from_numpy(z0.copy()).requires_grad_(True)
    opt = torch.optim.Adam([z], lr=1e-2 * float(zscale.mean()))
    first = last = None
    for _ in range(steps):
        y = torch.cat([z, h(z)], 1)
        loss = (c - 2 * (b * y).sum(1) + ((y @ gram) * y).sum(1)).sum()  # |T - [U, Phi] y|^2
        opt.zero_grad()
        loss.backward()
        opt.step()
        last = float(loss.detach()) / float(c.sum())
        first = last if first is None else first
    refined = errors(neural.NeuralShader(source, model, latents=z.detach().numpy()).shade, lights, refs)
    return {"projected_latents": base, "refined_latents": refined,
            "residual_energy_first_last": [round(first, 6), round(last, 6)]}


def position(bake, source, lights, refs, octaves, epochs=120):
    """neural.fit's diffuse model (the same data, widths, optimiser and schedule), with the texel
    position's Fourier features beside z / zscale at the MLP's input."""
    import torch

    torch.manual_seed(0)
    config = neural.FitConfig()
    n = source.direction_res
    rows = source.transport(0, source.n_texels).astype(np.float32)
    basis = bases.PCAShader(source, neural.LATENT_SIZE).basis.astype(np.float32)
    z = rows @ basis
    resid = rows - z @ basis.T
    zscale = np.maximum(z.std(0), 1e-6 * z.std(0).max()).astype(np.float32)
    rscale = float(np.sqrt(np.mean(resid.astype(np.float64) ** 2)))
    pos = bake.position.astype(np.float64)
    lo, hi = pos.min(0), pos.max(0)
    p = (2 * (pos - lo) / np.maximum(hi - lo, 1e-9) - 1).astype(np.float32)
    feats = [z / zscale] + [f(2 ** k * np.pi * p) for k in range(octaves) for f in (np.sin, np.cos)]
    x_all = np.concatenate(feats, 1).astype(np.float32)
    keep = np.sort(np.random.default_rng(config.seed).choice(len(rows), min(config.max_rows, len(rows)), replace=False))
    xt, rt = torch.from_numpy(x_all[keep]), torch.from_numpy(resid[keep] / np.float32(rscale))
    width = [x_all.shape[1]] + [config.hidden] * config.layers
    mlp = []
    for i in range(config.layers):
        lin = torch.nn.Linear(width[i], width[i + 1])
        bound = 1.0 / width[i] if i == 0 else math.sqrt(6.0 / width[i]) / config.w0
        torch.nn.init.uniform_(lin.weight, -bound, bound)
        torch.nn.init.uniform_(lin.bias, -bound, bound)
        mlp.append(lin)
    head = torch.nn.Linear(config.hidden, config.features)
    phi = torch.nn.Parameter(torch.zeros(n * n, config.features))
    opt = torch.optim.Adam([q for m in mlp + [head] for q in m.parameters()] + [phi], lr=config.lr, betas=config.betas)

    def features(x):
        for lin in mlp:
            x = torch.sin(config.w0 * lin(x))
        return head(x)

    t0 = time.perf_counter()
    for epoch in range(epochs):
        for g in opt.param_groups:
            g["lr"] = config.lr * config.decay ** (epoch // config.decay_epochs)
        perm = torch.randperm(len(xt), generator=torch.Generator().manual_seed(epoch))
        for a in range(0, len(xt), config.batch):
            idx = perm[a:a + config.batch]
            loss = torch.mean((features(xt[idx]) @ phi.T - rt[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
    fit_s = time.perf_counter() - t0
    with torch.no_grad():
        h = features(torch.from_numpy(x_all)).numpy()
    omega = np.float32(sphere.texel_solid_angle(n))
    coeffs = np.concatenate([z, h], 1) * omega
    span_t = np.concatenate([basis, phi.detach().numpy() * np.float32(rscale)], 1).T
    return {"octaves": octaves, "fit_s": round(fit_s, 1),
            "neural": errors(lambda light: source.albedo * (coeffs @ (span_t @ light)), lights, refs)}


def corrections(source, lights, refs, ks=(8, 16, 32, 64)):
    pca = bases.PCAShader(source, 320)
    rows = source.transport(0, source.n_texels).astype(np.float32)
    resid = rows - (rows @ pca.basis) @ pca.basis.T
    omega = np.float32(sphere.texel_solid_angle(source.direction_res))
    total = float((resid.astype(np.float64) ** 2).sum())
    out = {"pca320": errors(pca.shade, lights, refs)}
    for k in ks:
        top = np.argpartition(-np.abs(resid), k - 1, axis=1)[:, :k]
        kept = np.take_along_axis(resid, top, axis=1)
        w = kept * omega
        out[f"pca320_plus_top{k}"] = {
            "residual_energy_kept": round(float((kept.astype(np.float64) ** 2).sum()) / total, 3),
            "error": errors(lambda light: pca.shade(light) + source.albedo * np.einsum("tk,tkc->tc", w, light[top]),
                            lights, refs)}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", choices=("refine", "position", "corrections"))
    ap.add_argument("--scene", default="default", choices=("default", "sphere"))
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--octaves", type=int, default=6)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    bake, source, exact = neural_eval.scene(a.scene, 128, 64)
    lights = bench.evaluation_lights(64, 3, seed=7, names=envmap.TRAINING_HDRIS)
    refs = [exact.shade(light) for _, _, light in lights]
    if a.experiment == "refine":
        result = refine(source, lights, refs, a.steps)
    elif a.experiment == "position":
        result = position(bake, source, lights, refs, a.octaves)
    else:
        result = corrections(source, lights, refs)
    print({"scene": a.scene, "experiment": a.experiment, "mean_worst_percent": result})


if __name__ == "__main__":
    main()
