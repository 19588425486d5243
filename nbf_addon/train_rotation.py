"""Training of the rotation network R of `lightcode` (torch; the training worker or a shell only).

    python -m nbf_addon pretrain-rotation --out nbf_addon/data/rotation_base.safetensors

R is trained last and on environment maps only, as the supplement says: skies of the training
HDRIs (never sunrise, sunset or night; the command line leaves one out to validate on, studio by
default), each colour channel a map, under random rotations, with
random longitude crops and random mixtures of two rotated skies so that R sees more than five
skies. A sample is a sky S at 64^2 directions (each texel the mean of 4 x 4 lookups of a 256^2 map)
and its rotation S(Q d); the loss is the relative squared error of the decoded rotated latent,
K P F(Q) K^+ S, against the encoding of the rotated sky itself, K K^+ S(Q d): what R adds to
the error of encoding the rotated map directly. Adam, betas (0.5, 0.999), lr 1e-4, x0.95 every
20 epochs of 50 steps (the supplement's settings), 4 rotations of 4 skies a step. R starts at the
least-squares re-projection, and training barely moves it (docs/neural-status.md). Seeded: two
runs give the same weights.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from . import datasets, envmap, lightcode, sphere
from .errors import Cancelled


class Skies:
    """The training skies as (oversample n)^2 octahedral maps (one per HDRI), rotated by gathers.
    Only training HDRIs are accepted (datasets.training_equirect refuses the others)."""

    def __init__(self, n: int = 64, oversample: int = 4, names=envmap.TRAINING_HDRIS):
        self.n = n
        self.names = list(names)
        self.fine_n = n * oversample
        self.maps = []
        for name in names:
            sky, _ = lightcode.split(datasets.training_equirect(name))
            self.maps.append(envmap.equirect_to_octahedral(datasets.box_downsample(sky, 4), self.fine_n))
        g = (np.arange(self.fine_n) + 0.5) / self.fine_n
        u, v = np.meshgrid(g, g)
        k = oversample
        d = sphere.equal_area_square_to_sphere(u, v)
        self.sub = d.reshape(n, k, n, k, 3).transpose(0, 2, 1, 3, 4).reshape(n * n * k * k, 3)
        self.k2 = k * k
        self.fine_dirs = sphere.texel_directions(self.fine_n).astype(np.float64)

    def sample(self, rng) -> list:
        """A random sky: [(map index, channel, weight, rotation Q0, crop)...]; S(d) = sum w f(Q0 d)."""
        terms = []
        for _ in range(1 + int(rng.random() < 0.5)):
            crop = None
            if rng.random() < 0.25:  # keep a window of azimuths in the map's own frame
                start = rng.uniform(-np.pi, np.pi)
                crop = (start, rng.uniform(0.4, 0.6) * np.pi)
            terms.append((int(rng.integers(len(self.maps))), int(rng.integers(3)), rng.uniform(0.2, 1.0),
                          datasets.random_rotation(rng), crop))
        return terms

    def render(self, terms, rotation) -> np.ndarray:
        """(n^2,) the sky of `terms` seen under `rotation`: S(R d)."""
        out = np.zeros(self.n * self.n)
        for index, channel, weight, q0, crop in terms:
            f = self.maps[index][:, channel].astype(np.float64)
            if crop is not None:
                az = np.arctan2(self.fine_dirs[:, 1], self.fine_dirs[:, 0])
                f = np.where(np.abs(np.angle(np.exp(1j * (az - crop[0])))) < crop[1] / 2, f, 0.0)
            idx = sphere.direction_to_texel(self.sub @ (q0 @ rotation).T, self.fine_n)
            out += weight * f[idx].reshape(self.n * self.n, self.k2).mean(axis=1)
        return out


class TorchR(torch.nn.Module):
    def __init__(self, model: lightcode.RotationModel):
        super().__init__()
        self.g = torch.nn.ModuleList()
        for w, b in model.layers:
            layer = torch.nn.Linear(w.shape[1], w.shape[0])
            with torch.no_grad():
                layer.weight.copy_(torch.from_numpy(np.asarray(w, np.float32)))
                layer.bias.copy_(torch.from_numpy(np.asarray(b, np.float32)))
            self.g.append(layer)
        self.mixing = torch.nn.Parameter(torch.from_numpy(model.mixing.astype(np.float32)))
        self.spacing = lightcode.spacing()
        self.kappa = lightcode.kappa()

    def f(self, a: torch.Tensor) -> torch.Tensor:
        x = a[:, None]
        for i, layer in enumerate(self.g):
            x = layer(x)
            if i < len(self.g) - 1:
                x = torch.nn.functional.silu(x)
        return torch.exp(0.5 * self.kappa * (torch.cos(a * self.spacing) - 1.0)) * (1.0 + x[:, 0])

    def kernel_matrix(self, angles: np.ndarray) -> torch.Tensor:
        a = torch.from_numpy(angles.astype(np.float32))
        mask = a < lightcode.CUTOFF
        out = torch.zeros_like(a)
        out[mask] = self.f(a[mask])
        return out

    def to_model(self, info: dict) -> lightcode.RotationModel:
        layers = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy()) for m in self.g]
        return lightcode.RotationModel(layers, self.mixing.detach().numpy().astype(np.float64), info)


def _batch(skies: Skies, rng, rotations: int, per_rotation: int):
    out = []
    for _ in range(rotations):
        q = datasets.random_rotation(rng)
        terms = [skies.sample(rng) for _ in range(per_rotation)]
        src = np.stack([skies.render(t, np.eye(3)) for t in terms], axis=1)  # (n^2, b)
        dst = np.stack([skies.render(t, q) for t in terms], axis=1)
        s = np.maximum(src.mean(axis=0), 1e-12)
        out.append((lightcode.angles(q), src / s, dst / s))
    return out


def relative_error(net: TorchR, batch, n: int) -> torch.Tensor:
    """R's error against encoding the rotated sky directly: |K (P F(Q) z - K^+ S_Q)|^2 / |K K^+ S_Q|^2,
    the part of the error that R adds (what the sky loses to the centres either way is not R's)."""
    dec = torch.from_numpy(np.array(lightcode.decoder_matrix(n)))
    enc = torch.from_numpy(lightcode.encoder_matrix(n).astype(np.float32))
    num = 0.0
    den = 0.0
    for angles, src, dst in batch:
        z = enc @ torch.from_numpy(src.astype(np.float32))
        target = dec @ (enc @ torch.from_numpy(dst.astype(np.float32)))
        pred = dec @ (net.mixing @ (net.kernel_matrix(angles) @ z))
        num = num + ((pred - target) ** 2).sum()
        den = den + (target ** 2).sum()
    return num / den


def fit(steps: int = 1500, n: int = 64, seed: int = 0, lr: float = 1e-4, rotations: int = 4, per_rotation: int = 4,
        epoch_steps: int = 50, decay_epochs: int = 20, decay: float = 0.95, progress=None, cancelled=None,
        skies: Skies | None = None, train_mixing: bool = True,
        start: lightcode.RotationModel | None = None, validation: Skies | None = None,
        held_out_rotations: int = 8) -> lightcode.RotationModel:
    """Train R from `start` (default: its initial form, the least-squares re-projection); returns the numpy model with
    the lowest held-out error (checked every epoch; step 0, the initial form, counts too). The
    held-out set is `held_out_rotations` fixed rotations of 4 skies from `validation` (skies R never trains on, such
    as a training HDRI left out of `skies`), or from `skies` when it is None. `progress` gets dicts
    with step, fraction, loss and the held-out error; `cancelled()` is checked between steps and
    raises Cancelled (nothing is saved)."""
    from .train import set_threads

    set_threads()
    torch.manual_seed(seed)
    skies = skies or Skies(n)
    held_out = _batch(validation or skies, np.random.default_rng(10_000 + seed), held_out_rotations, 4)  # fixed
    net = TorchR(start or lightcode.RotationModel.initial())
    params = list(net.g.parameters()) + ([net.mixing] if train_mixing else [])
    opt = torch.optim.Adam(params, lr=lr, betas=(0.5, 0.999))
    with torch.no_grad():
        start_error = float(relative_error(net, held_out, n))
    best = (start_error, 0, net.to_model({}))
    t0 = time.perf_counter()
    history = []
    for step in range(steps):
        if cancelled is not None and cancelled():
            raise Cancelled("rotation training cancelled; nothing was saved")
        rng = np.random.default_rng([seed, step])
        loss = relative_error(net, _batch(skies, rng, rotations, per_rotation), n)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"the rotation loss became {float(loss)} at step {step}; nothing was saved")
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (step + 1) % (epoch_steps * decay_epochs) == 0:
            for group in opt.param_groups:
                group["lr"] *= decay
        if (step + 1) % epoch_steps == 0 or step + 1 == steps:
            with torch.no_grad():
                held = float(relative_error(net, held_out, n))
            history.append((step + 1, float(loss.detach()), held))
            if held < best[0]:
                best = (held, step + 1, net.to_model({}))
            if progress is not None:
                progress({"step": step + 1, "fraction": (step + 1) / steps, "loss": float(loss.detach()),
                          "held_out": held, "seconds": time.perf_counter() - t0})
    with torch.no_grad():
        end_error = float(relative_error(net, held_out, n))
    held, kept_step, model = best
    model.info = {"trained_steps": steps, "kept_step": kept_step, "seed": seed, "lr": lr, "n": n,
                  "train_mixing": train_mixing, "seconds": round(time.perf_counter() - t0, 1),
                  "held_out_start": start_error, "held_out_end": end_error, "held_out_kept": held,
                  "hdris": skies.names, "validation_hdris": validation.names if validation else None,
                  "history": history}
    return model


def held_out_error(model: lightcode.RotationModel, n: int = 64, seed: int = 0, skies: Skies | None = None,
                   rotations: int = 8) -> float:
    """The held-out error `fit` selects on, over `rotations` fixed rotations of 4 skies from `skies`
    (pass fit's `validation`, or its `skies` when it had none, and its `held_out_rotations`)."""
    skies = skies or Skies(n)
    with torch.no_grad():
        batch = _batch(skies, np.random.default_rng(10_000 + seed), rotations, 4)
        return float(relative_error(TorchR(model), batch, n))

