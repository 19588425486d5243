"""Training of the neural basis networks (supplement section 3.1), on the CPU or CUDA.

- Adam, betas (0.5, 0.999), lr 1e-4, x0.95 every 20 epochs (an epoch is `epoch_steps` steps).
- P is trained jointly with DPI or TPI for `joint_epochs`; then the decoder is frozen, and every
  `refresh_epochs` one epoch trains the decoder alone so it keeps its reconstruction ability.
- R is trained last, everything else frozen, on environment maps only.
- Losses: relative integral error, plus reconstruction. VGG weights cannot be downloaded here; the
  perceptual term is replaced by an L1 term on the maps' finite differences across texels
  (edges of shadows and highlights), which, like VGG features, penalises blur.
- Each step draws its batch from a generator seeded by (seed, step): two runs with the same seed
  give the same weights, and a resumed run continues exactly where it stopped.
- A non-finite or exploding loss stops training, keeps the last good checkpoint and raises
  TrainingDiverged with a clear message. cancelled() is checked between steps; a cancel saves a
  checkpoint first, so training resumes from it.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from . import io
from .errors import Cancelled, InputError
from .networks import NeuralBasis, exact_integral, normalise, rotation_6d


class TrainingDiverged(Exception):
    """The loss became NaN/Inf or exploded; the last good checkpoint is kept."""


@dataclass
class TrainConfig:
    n: int = 32
    mode: str = "dpi"  # 'dpi', 'tpi' or 'rotation'
    steps: int = 2000
    batch: int = 32
    lr: float = 1e-4
    betas: tuple = (0.5, 0.999)
    epoch_steps: int = 50
    decay_epochs: int = 20
    decay: float = 0.95
    joint_epochs: int = 20
    refresh_epochs: int = 20
    recon_weight: float = 0.5
    gradient_weight: float = 0.5
    seed: int = 0
    width: int = 32
    hidden: int = 128
    checkpoint_every: int = 200
    explode_factor: float = 1e4


@dataclass
class TrainState:
    step: int = 0
    losses: list = field(default_factory=list)  # (step, loss) every epoch
    seconds: float = 0.0


def set_threads():
    torch.set_num_threads(max(1, os.cpu_count() or 1))


def device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


# ---------------------------------------------------------------- checkpoints (safetensors, no pickle)
def save_checkpoint(path: str, model: NeuralBasis, optimizer, config: TrainConfig, state: TrainState) -> None:
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    opt = optimizer.state_dict() if optimizer is not None else {"state": {}, "param_groups": []}
    for pid, st in opt["state"].items():
        for k, v in st.items():
            tensors[f"opt.{pid}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
    meta = {"format": "nbf-model-1", "config": json.dumps(asdict(config)), "model": json.dumps(model.config()),
            "state": json.dumps(asdict(state)),
            "param_groups": json.dumps([{k: v for k, v in g.items() if k != "params"} for g in opt["param_groups"]])}
    with io.atomic_path(path) as tmp:
        save_file(tensors, tmp, metadata=meta)


def load_checkpoint(path: str, map_location="cpu"):
    """-> (model, optimizer state tensors, config, state). Refuses files that are not NBF models."""
    from safetensors import safe_open

    if not os.path.isfile(path):
        raise InputError(f"no model at {path}")
    try:
        with safe_open(path, framework="pt", device=str(map_location)) as f:
            meta = f.metadata() or {}
            if meta.get("format") != "nbf-model-1":
                raise InputError(f"{os.path.basename(path)} is not an NBF model (format {meta.get('format')!r})")
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"cannot read model {os.path.basename(path)}: {e}") from e
    mcfg = json.loads(meta["model"])
    model = NeuralBasis(mcfg["n"], mcfg["width"], mcfg["hidden"])
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    cfg = json.loads(meta["config"])
    cfg["betas"] = tuple(cfg["betas"])
    state = TrainState(**json.loads(meta["state"]))
    opt = {k[4:]: v for k, v in tensors.items() if k.startswith("opt.")}
    return model, opt, TrainConfig(**cfg), state, json.loads(meta.get("param_groups", "[]"))


def model_hash(model: NeuralBasis) -> str:
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------- losses
def gradient_l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    n = int(round(math.sqrt(a.shape[1])))
    a, b = a.reshape(-1, n, n), b.reshape(-1, n, n)
    dx = (a[:, :, 1:] - a[:, :, :-1]) - (b[:, :, 1:] - b[:, :, :-1])
    dy = (a[:, 1:, :] - a[:, :-1, :]) - (b[:, 1:, :] - b[:, :-1, :])
    return dx.abs().mean() + dy.abs().mean()


def reconstruction(model: NeuralBasis, f: torch.Tensor, z: torch.Tensor, config: TrainConfig) -> torch.Tensor:
    rec = model.decoder(z)
    return (rec - f).abs().mean() + config.gradient_weight * gradient_l1(rec, f)


def relative_integral_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    # normalised maps have mean 1, so integrals are O(4 pi); the floor keeps dark pairs from dominating
    return ((pred - target).abs() / (target.abs() + 0.05 * 4 * math.pi)).mean()


# ---------------------------------------------------------------- data
class Pools:
    """Fixed pools of maps, (count, n*n) float32 each: 'light', 'transport', 'visibility', 'brdf'."""

    def __init__(self, **pools):
        self.pools = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in pools.items()}
        sizes = {v.shape[1] for v in self.pools.values()}
        if len(sizes) != 1:
            raise InputError(f"all maps must have the same resolution, got {sorted(sizes)}")
        self.texels = sizes.pop()

    def draw(self, name: str, gen: torch.Generator, batch: int) -> torch.Tensor:
        pool = self.pools[name]
        return pool[torch.randint(len(pool), (batch,), generator=gen)]


def _phase(config: TrainConfig, step: int) -> str:
    """'joint' for the first joint_epochs, then 'frozen' with a 'decoder' epoch every refresh_epochs."""
    epoch = step // config.epoch_steps
    if epoch < config.joint_epochs:
        return "joint"
    if config.refresh_epochs and (epoch - config.joint_epochs) % config.refresh_epochs == config.refresh_epochs - 1:
        return "decoder"
    return "frozen"


def _trainable(model: NeuralBasis, config: TrainConfig, phase: str):
    head = model.dpi if config.mode == "dpi" else model.tpi
    groups = {"encoder": model.encoder, "decoder": model.decoder, "head": head, "rotation": model.rotation}
    if config.mode == "rotation":
        on = {"rotation"}
    elif phase == "joint":
        on = {"encoder", "decoder", "head"}
    elif phase == "decoder":
        on = {"decoder"}
    else:
        on = {"encoder", "head"}
    for name, module in groups.items():
        for p in module.parameters():
            p.requires_grad_(name in on)


def step_loss(model: NeuralBasis, pools: Pools, config: TrainConfig, gen: torch.Generator, dev) -> dict:
    b = config.batch
    if config.mode == "rotation":
        from . import datasets

        light = pools.draw("light", gen, b).to(dev)
        n = model.n
        rng = np.random.default_rng(int(torch.randint(2**31, (1,), generator=gen)))
        rots = np.stack([datasets.random_rotation(rng) for _ in range(b)])
        rotated = torch.as_tensor(np.stack([rotate_map(m, r, n) for m, r in zip(light.cpu().numpy(), rots)])).to(dev)
        fl, _ = normalise(light)
        fr, _ = normalise(rotated)
        with torch.no_grad():
            target = model.encoder(fr)
        pred = model.rotation(model.encoder(fl).detach(), rotation_6d(rots).to(dev))
        latent = (pred - target).pow(2).mean() / (target.pow(2).mean() + 1e-8)
        return {"loss": latent, "latent": latent}
    light = pools.draw("light", gen, b).to(dev)
    fl, _ = normalise(light)
    if config.mode == "dpi":
        others = [pools.draw("transport", gen, b).to(dev)]
        head = model.dpi
    else:
        others = [pools.draw("visibility", gen, b).to(dev), pools.draw("brdf", gen, b).to(dev)]
        head = model.tpi
    fo = [normalise(o)[0] for o in others]
    maps = [fl] + fo
    z = [model.encoder(m) for m in maps]
    pred = head(*z)
    target = exact_integral(*maps)
    integral = relative_integral_error(pred, target)
    rec = sum(reconstruction(model, m, zz, config) for m, zz in zip(maps, z)) / len(maps)
    return {"loss": integral + config.recon_weight * rec, "integral": integral, "recon": rec}


def rotate_map(light: np.ndarray, rotation: np.ndarray, n: int) -> np.ndarray:
    """L'(d) = L(R d) by nearest-texel lookup (training targets for R; the bake uses the exact splat)."""
    from . import sphere

    d = sphere.texel_directions(n).astype(np.float64)
    return light[sphere.direction_to_texel(d @ np.asarray(rotation).T, n)]


# ---------------------------------------------------------------- the loop
def train(pools: Pools, config: TrainConfig, checkpoint: str, model: NeuralBasis | None = None,
          progress=None, cancelled=None, resume: bool = True) -> tuple[NeuralBasis, TrainState]:
    """Train (or continue training) and return the model and its state; checkpoints to `checkpoint`.

    progress(dict) is called once an epoch with step, loss, phase and fraction.
    """
    set_threads()
    dev = device()
    torch.manual_seed(config.seed)
    state = TrainState()
    opt_tensors, groups = {}, []
    if resume and os.path.isfile(checkpoint):
        model, opt_tensors, saved_cfg, state, groups = load_checkpoint(checkpoint)
        if saved_cfg.mode != config.mode or saved_cfg.n != config.n:
            raise InputError(f"{os.path.basename(checkpoint)} holds a {saved_cfg.mode} run at n={saved_cfg.n}, "
                             f"not {config.mode} at n={config.n}: pick another checkpoint")
        if saved_cfg.mode == config.mode and state.step >= config.steps:
            return model.to(dev), state
        opt_tensors = opt_tensors if saved_cfg.mode == config.mode else {}
    elif model is None:
        model = NeuralBasis(config.n, config.width, config.hidden)
    if pools.texels != model.n ** 2:
        raise InputError(f"maps are {int(math.sqrt(pools.texels))}^2, the model takes {model.n}^2")
    model.to(dev).train()
    params = list(model.parameters())
    optimizer = torch.optim.Adam(params, lr=config.lr, betas=config.betas)
    if opt_tensors:
        _restore_optimizer(optimizer, opt_tensors)
    good = {k: v.detach().clone() for k, v in model.state_dict().items()}
    baseline = None
    t0 = time.perf_counter() - state.seconds
    while state.step < config.steps:
        if cancelled is not None and cancelled():
            state.seconds = time.perf_counter() - t0
            save_checkpoint(checkpoint, model, optimizer, config, state)
            raise Cancelled(f"training cancelled at step {state.step}; it resumes from {checkpoint}")
        phase = _phase(config, state.step)
        _trainable(model, config, phase)
        epoch = state.step // config.epoch_steps
        for g in optimizer.param_groups:
            g["lr"] = config.lr * config.decay ** (epoch // config.decay_epochs)
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + state.step)
        losses = step_loss(model, pools, config, gen, dev)
        loss = losses["loss"]
        value = float(loss.detach())
        if not math.isfinite(value) or (baseline is not None and value > config.explode_factor * baseline):
            model.load_state_dict(good)
            raise TrainingDiverged(f"training diverged at step {state.step} (loss {value:.3g}); "
                                   f"the last good checkpoint {os.path.basename(checkpoint)} is kept")
        baseline = value if baseline is None else 0.98 * baseline + 0.02 * value
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        optimizer.step()
        state.step += 1
        if state.step % config.epoch_steps == 0 or state.step == config.steps:
            state.losses.append((state.step, baseline))
            if progress is not None:
                progress({"step": state.step, "steps": config.steps, "loss": baseline, "phase": phase,
                          "fraction": state.step / config.steps,
                          **{k: float(v.detach()) for k, v in losses.items() if k != "loss"}})
        if state.step % config.checkpoint_every == 0 or state.step == config.steps:
            state.seconds = time.perf_counter() - t0
            save_checkpoint(checkpoint, model, optimizer, config, state)
            good = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for p in model.parameters():
        p.requires_grad_(True)
    return model, state


def _restore_optimizer(optimizer, tensors: dict) -> None:
    sd = optimizer.state_dict()
    state = {}
    for key, value in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    sd["state"] = state
    optimizer.load_state_dict(sd)


@torch.no_grad()
def evaluate(model: NeuralBasis, pools: Pools, mode: str, count: int = 256, seed: int = 12345) -> float:
    """Relative error of the predicted integrals over `count` random pairs/triples (unnormalised units)."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    light = pools.draw("light", gen, count)
    names = ["transport"] if mode == "dpi" else ["visibility", "brdf"]
    others = [pools.draw(k, gen, count) for k in names]
    normed = [normalise(m) for m in [light] + others]
    z = [model.encoder(f) for f, _ in normed]
    head = model.dpi if mode == "dpi" else model.tpi
    scale = torch.ones(count)
    for _, s in normed:
        scale = scale * s
    pred = head(*z) * scale
    target = exact_integral(light, *others)
    return float((pred - target).abs().sum() / target.abs().sum())
