"""NEURAL: the scene's transport in a 3 x 8 x 8 latent per texel, decoded by a linear path (the
scene's PCA basis) plus a learned non-linear residual, with the light entering last.

Per texel function T (diffuse transport V max(0, n.w) / pi, or glossy V rho cos toward the camera):
- latent   z = U^T T, 192 floats (the LATENT_SHAPE texture written by `write_latents`), U the scene's
  192 leading principal directions;
- decoder  D(z) = U z + Phi h(z), h a SIREN MLP (sine activations, w0 = 3) to K features and Phi
  K learned basis maps: an encoder/decoder with no skip connection around the latent;
- DPI      <L, D(z)> = [z, h(z)] . [U, Phi]^T L. The texel part [z, h(z)] is computed once at
  encode time and cached; a relight projects the light on the 192 + K basis maps (one small
  matrix product) and takes one dot product per texel, as PCA does.
- TPI      for glossy texels the texel-only product V rho (visibility times the GGX slice toward
  the scene camera) is formed at encode time, so TPI(L, V, rho) = DPI(L, V rho) with the same
  model form, fitted to the glossy rows.
- lobe core for glossy texels, the k = 32 directions where rho cos is largest (found from the
  geometry and the camera) are kept exactly: only their visibility bits are data. The latent is
  fitted to the rest of the row (`masked_latents`), the decoder is trained off the core, and a
  relight adds sum_j w_j L(core_j) with w the exact values less the decoded ones. A sharp lobe
  turns with the normal across a curved surface, which no fixed span of a few hundred maps
  follows; its core does.

Why this form and not the paper's (docs/neural-status.md): a DPI non-linear in both latents re-runs
the network per texel per relight (about 0.5 s at 256^2 here); a separable form with a *linear*
texel code cannot beat PCA; a non-linear decoder of a 192-float code can, because the scene's
transport lies near a low-dimensional curved manifold that no linear subspace holds. The linear
path makes the result start exactly at PCA, and the residual only improves it.

Inference is numpy only (the UI process never imports torch); `fit` needs torch and runs in the
training worker. Models are safetensors (numpy), never pickle.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import envmap, io, limits, linalg, sphere
from .errors import Cancelled, InputError

FORMAT = "nbf-scene-model-1"
LATENT_FORMAT = 1
LATENT_SHAPE = (3, 8, 8)
LATENT_SIZE = 192


class TrainingDiverged(Exception):
    """The loss became NaN/Inf or exploded; the last good checkpoint is kept."""


@dataclass
class FitConfig:
    """Per-scene fit (the paper's per-scene fine-tuning). Adam with betas (0.5, 0.999) and a x0.95
    decay every 20 epochs as in the supplement; lr 1e-3, because this small MLP, unlike the
    paper's convolutions, trains stably there and the CPU budget is minutes."""

    features: int = 128
    hidden: int = 512  # the diffuse model's sine layers
    # The glossy model's: half as wide, as accurate on the training HDRIs (2.76% against 2.75%
    # mean, sphere at roughness 0.4), and its MLP, which a camera move re-runs over every glossy
    # texel, about 3.5x cheaper (docs/neural-status.md)
    glossy_hidden: int = 256
    # The glossy model's lobe core: each glossy texel's `glossy_core` directions of largest rho cos
    # are kept exactly (their visibility bits), and the latent and the decoder fit the rest
    # (docs/neural-status.md). 0 turns it off.
    glossy_core: int = 32
    layers: int = 3
    w0: float = 3.0
    epochs: int = 120
    batch: int = 512
    lr: float = 1e-3
    betas: tuple = (0.5, 0.999)
    decay_epochs: int = 20
    decay: float = 0.95
    max_rows: int = 16384
    # try the shipped transport base (transport_base.py) where one fits this configuration, and
    # start from it where it lowers the start's loss by transport_base.MIN_START_DROP or more;
    # False, like a base that does not, starts at PCA with Phi = 0
    base: bool = True
    seed: int = 0
    checkpoint_every: int = 10
    explode_factor: float = 1e4

    @classmethod
    def from_fields(cls, fields) -> "FitConfig":
        """A configuration from a JSON object's fields (`python -m nbf_addon train --config`, which
        nbf.train passes), each checked against its field's type and range: InputError in one line
        for an unknown field, a value of another type, or a size or rate out of range."""
        if not isinstance(fields, dict):
            raise InputError(f"--config is not a fit configuration: a JSON object of FitConfig fields, not "
                             f"{type(fields).__name__}")
        defaults = cls()
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise InputError(f"--config: no fit setting named {', '.join(unknown)}")
        values = {}
        for name, value in fields.items():
            default = getattr(defaults, name)
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool)
            elif isinstance(default, float):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            else:  # betas: two numbers in [0, 1)
                ok = (isinstance(value, (list, tuple)) and len(value) == 2
                      and all(isinstance(b, (int, float)) and not isinstance(b, bool) and 0 <= b < 1 for b in value))
                value = tuple(value) if ok else value
            if not ok:
                kind = ("true or false" if isinstance(default, bool) else "a whole number" if isinstance(default, int)
                        else "a finite number" if isinstance(default, float) else "two numbers from 0 to below 1")
                raise InputError(f"--config: {name} {json.dumps(value)} should be {kind}, like {json.dumps(default)}")
            values[name] = value
        config = cls(**values)
        limits.check("--config epochs", config.epochs, limits.EPOCHS)
        limits.check("--config glossy_core", config.glossy_core, limits.CORE)
        for name in ("features", "hidden", "glossy_hidden", "layers", "batch", "decay_epochs", "max_rows",
                     "checkpoint_every"):
            if getattr(config, name) < 1:
                raise InputError(f"--config: {name} {getattr(config, name)}: use 1 or more")
        if not (config.lr > 0 and config.decay > 0 and config.w0 > 0 and config.explode_factor > 1):
            raise InputError("--config: lr, decay and w0 must be above 0, explode_factor above 1")
        return config


@dataclass
class SceneModel:
    direction_res: int
    kind: str  # 'diffuse' or 'glossy'
    basis: np.ndarray  # (N^2, 192) orthonormal columns
    zscale: np.ndarray  # (192,) the MLP sees z / zscale
    layers: list  # [(W (out, in), b (out,))...]: sine layers, then the linear output
    phi: np.ndarray  # (N^2, K) learned residual basis maps
    w0: float = 3.0
    source_hash: str = ""
    info: dict = field(default_factory=dict)
    core: int = 0  # glossy lobe-core directions kept exactly per texel (0: none)

    @property
    def features(self) -> int:
        return self.phi.shape[1]

    @property
    def hash(self) -> str:
        h = hashlib.sha256((f"{FORMAT}:{self.direction_res}:{self.kind}:{self.w0}"
                            + (f":core{self.core}" if self.core else "")).encode())
        for a in [self.basis, self.zscale, self.phi] + [x for wb in self.layers for x in wb]:
            h.update(np.ascontiguousarray(a, np.float32).tobytes())
        return h.hexdigest()[:16]

    def latents(self, rows: np.ndarray, core: np.ndarray | None = None, projector=None) -> np.ndarray:
        """(m, N^2) functions -> (m, 192) latents. A model with a lobe core needs each row's core
        directions (m, core) and fits the latent to the rest of the row (`masked_latents`; give
        `projector`, U U^T, when encoding in several calls)."""
        if self.core:
            if core is None:
                raise InputError("this glossy model keeps a lobe core: give the rows' core directions")
            return masked_latents(rows, self.basis, core, projector=projector)
        return np.asarray(rows, np.float32) @ self.basis

    def residual_features(self, z: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """(m, 192) latents -> (m, K) h(z), the non-linear half of the decoder, in float32.

        1 / zscale and w0 are folded into the weights, so a layer is one product, one bias add and
        one sine, in place (about 15% faster at 256^2 texels than scaling the activations)."""
        f32 = np.float32
        w0 = f32(self.w0)
        weights = [(w * w0).T for w, _ in self.layers[:-1]] + [self.layers[-1][0].T]
        weights[0] = weights[0] / self.zscale[:, None]
        weights = [np.ascontiguousarray(w, f32) for w in weights]
        biases = [np.asarray(b, f32) * w0 for _, b in self.layers[:-1]] + [np.asarray(self.layers[-1][1], f32)]
        out = np.empty((len(z), self.features), f32)
        for a in range(0, len(z), chunk):
            x = np.asarray(z[a:a + chunk], f32)
            for w, b in zip(weights[:-1], biases[:-1]):
                x = x @ w
                x += b
                np.sin(x, out=x)
            x = x @ weights[-1]
            x += biases[-1]
            out[a:a + chunk] = x
        return out

    def decode(self, z: np.ndarray) -> np.ndarray:
        """(m, 192) latents -> (m, N^2) reconstructed functions."""
        return z @ self.basis.T + self.residual_features(z) @ self.phi.T

    def rounded_to_half(self) -> "SceneModel":
        """A copy whose weights are the nearest float16 values (held as float32): what a file saved
        with half=True loads as, with the same hash. The basis and zscale stay float32: the lobe
        core's masked latents need the basis orthonormal to float32 precision (float16 makes
        I - A A^T indefinite), and the MLP divides by zscale, whose smallest entries float16 loses."""
        def r(a):
            a = np.asarray(a, np.float32)
            with np.errstate(over="ignore"):  # an overflow is refused below
                h = a.astype(np.float16).astype(np.float32)
            # weights far below the largest may round to 0, not the others, and none may overflow
            if not np.all(np.isfinite(h)) or np.any((h == 0) & (np.abs(a) > 1e-4 * np.abs(a).max())):
                raise InputError("these weights do not fit in float16 (too large, or small ones lost): save in float32")
            return h

        f32 = np.float32  # the basis and zscale (192 floats; the MLP divides by it) stay float32
        return SceneModel(self.direction_res, self.kind, np.asarray(self.basis, f32), np.asarray(self.zscale, f32),
                          [(r(w), r(b)) for w, b in self.layers], r(self.phi), self.w0, self.source_hash,
                          dict(self.info), self.core)

    # -- file: safetensors (numpy), metadata strings
    def save(self, path: str, half: bool = False) -> None:
        """float32, or with half=True float16 but for the basis and zscale (the model is rounded
        first, so the file's hash is that of `rounded_to_half()`, and it loads as float32)."""
        from safetensors.numpy import save_file

        model = self.rounded_to_half() if half else self
        tensors = {"basis": model.basis, "zscale": model.zscale, "phi": model.phi}
        for i, (w, b) in enumerate(model.layers):
            tensors[f"layer{i}.weight"], tensors[f"layer{i}.bias"] = w, b
        dtype = np.float16 if half else np.float32
        tensors = {k: np.ascontiguousarray(v, np.float32 if k in ("basis", "zscale") else dtype)
                   for k, v in tensors.items()}
        meta = {"format": FORMAT, "direction_res": str(self.direction_res), "kind": self.kind,
                "w0": repr(self.w0), "layers": str(len(self.layers)), "source_hash": self.source_hash,
                "model_hash": model.hash, "info": json.dumps(self.info), "core": str(self.core)}
        with io.atomic_path(path) as tmp:
            save_file(tensors, tmp, metadata=meta)

    @classmethod
    def load(cls, path: str) -> "SceneModel":
        if not os.path.isfile(path):
            raise InputError(f"no neural model at {path}: run Train first")

        def build(meta, t):
            if meta.get("format") != FORMAT:
                raise InputError(f"{os.path.basename(path)} is not an NBF scene model "
                                 f"(format {meta.get('format')!r}, this version reads {FORMAT!r}): train again")
            t = {k: np.asarray(v, np.float32) for k, v in t.items()}  # float16 files load as float32
            layers = [(t[f"layer{i}.weight"], t[f"layer{i}.bias"]) for i in range(int(meta["layers"]))]
            return cls(int(meta["direction_res"]), meta["kind"], t["basis"], t["zscale"], layers, t["phi"],
                       float(meta["w0"]), meta.get("source_hash", ""), json.loads(meta.get("info", "{}")),
                       int(meta.get("core", "0")))

        return io.load_model_file(path, "neural model", build, "train again")


# masked_latents reads A A^T from the projector U U^T up to this many directions (64 MB at 64^2);
# above it (128^2 directions: 1 GB) it gathers A = U[core] a chunk at a time instead
PROJECTOR_MAX = 4096


# where texels share their lobe core's directions this many to a set on average (or more), the
# work a set is done for all of them at once in products (masked_latents, the shader's core terms)
SHARED_SET_ROWS = 16


def projector_for(basis: np.ndarray):
    """U U^T for masked_latents, or None where it would be too large (`PROJECTOR_MAX`)."""
    return basis @ basis.T if len(basis) <= PROJECTOR_MAX else None


def masked_latents(rows: np.ndarray, basis: np.ndarray, core: np.ndarray, ridge: float = 1e-4,
                   chunk: int = 1024, projector: np.ndarray | None = None) -> np.ndarray:
    """The latents z minimising |(T - U z) off the core|^2 + ridge |z|^2, for rows T (m, N^2),
    orthonormal U (N^2, K) and each row's core directions (m, k): the core is kept exactly
    elsewhere, so the latent spends nothing on it.

    With y = U^T T', T' the row with its core set to 0, and A = U[core] (k x K a row), the normal
    matrix is (1 + ridge) I - A^T A, whose inverse by Woodbury needs only a k x k solve a row:
    z = (y + A^T ((1 + ridge) I - A A^T)^-1 A y) / (1 + ridge). One product U^T T' a chunk; the
    rest reads A, gathered (k x K a row): A y and A^T times the solve are k-term sums, not
    products over every direction.

    The k x k matrix depends on the core's set of directions only, and neighbouring texels often
    share it (on a plane under a distant camera, many texels share one set). Where there are at
    most half as many sets as rows, each set's matrix is inverted once and its rows multiply by
    the inverse; where sets average SHARED_SET_ROWS rows or more, each set's rows are fitted
    together in products, with one A; otherwise each row is solved by its own Cholesky factor.
    A A^T is read from the projector U U^T (`projector`, (N^2, N^2), formed here when not given
    and `projector_for` allows it), else formed from A. Rows of zeros get the latent 0."""
    rows = np.asarray(rows, np.float32)
    basis = np.asarray(basis, np.float32)
    live = rows.any(axis=1)  # a row of zeros (a glossy texel seen from behind) has the latent 0
    if not live.all():
        out = np.zeros((len(rows), basis.shape[1]), np.float32)
        out[live] = masked_latents(rows[live], basis, core[live], ridge, chunk, projector)
        return out
    core = np.sort(np.asarray(core, np.intp), axis=1)  # the solve does not depend on the order
    if projector is None:
        projector = projector_for(basis)
    out = np.empty((len(rows), basis.shape[1]), np.float32)
    k = core.shape[1]
    eye = (1.0 + ridge) * np.eye(k)

    def grams(c):  # A A^T for each row of directions c, float64
        if projector is not None:
            return projector.ravel().take(c[:, :, None] * len(projector) + c[:, None, :]).astype(np.float64)
        gathered = basis.take(c, axis=0).astype(np.float64)
        return gathered @ gathered.transpose(0, 2, 1)

    sets, which = _distinct_rows(core)
    shared = None
    if k and 2 * len(sets) <= len(core):  # each set's normal matrix inverted once
        shared = np.empty((len(sets), k, k))  # float64: the ridge lets the inverse reach 1e4
        for a in range(0, len(sets), chunk):
            shared[a:a + chunk] = np.linalg.inv(eye - grams(sets[a:a + chunk]))
    if shared is not None and SHARED_SET_ROWS * len(sets) <= len(core):
        # many rows a set: each set's rows together, with one A (k x K) for all of them, in products
        for a in range(0, len(rows), chunk):  # U^T T' in large products (small ones run 3x slower)
            t = rows[a:a + chunk].copy()
            np.put_along_axis(t, core[a:a + chunk], 0.0, axis=1)
            out[a:a + chunk] = t @ basis
        for c, idx, j in _set_members(sets, which):
            y, A = out[idx], basis[c]
            y += ((y @ A.T).astype(np.float64) @ shared[j]).astype(np.float32) @ A  # the inverse is symmetric
            out[idx] = y / np.float32(1.0 + ridge)
        return out
    gathered = np.empty((min(chunk, len(rows)), k, basis.shape[1]), np.float32)  # reused: no page faults a chunk
    for a in range(0, len(rows), chunk):
        t, c = rows[a:a + chunk].copy(), core[a:a + chunk]
        # the core zeroed before the product, not its share subtracted after: a sharp lobe's core
        # holds most of U^T T, and the difference would cancel to float32 rounding
        np.put_along_axis(t, c, 0.0, axis=1)
        y = t @ basis  # U^T T'
        A = np.take(basis, c, axis=0, out=gathered[:len(c)], mode="clip")  # (m, k, K), a row at a time
        ay = (A @ y[:, :, None]).astype(np.float64)
        if shared is not None:
            s = (shared[which[a:a + chunk]] @ ay)[:, :, 0]
        else:
            s = _spd_solve(eye - grams(c), ay[:, :, 0])
        y += (s.astype(np.float32)[:, None, :] @ A)[:, 0]  # z (1 + ridge) = U^T T' + A^T s
        out[a:a + chunk] = y / np.float32(1.0 + ridge)
    return out


def _distinct_rows(a: np.ndarray) -> tuple:
    """The distinct rows of an integer array (m, k) and each row's index among them: (rows, (m,)).
    Rows are told apart by a 64-bit hash of their entries, checked against the rows themselves
    (np.unique over rows, ten times slower at 65536 rows of 32, only if two differ under one hash)."""
    if a.shape[1] == 0:
        return a[:min(1, len(a))], np.zeros(len(a), np.intp)
    weights = np.random.default_rng(0).integers(1, 2 ** 63, a.shape[1], dtype=np.uint64) | np.uint64(1)
    keys = (a.astype(np.uint64) * weights).sum(axis=1)  # wraps modulo 2^64
    _, first, which = np.unique(keys, return_index=True, return_inverse=True)
    if not np.array_equal(a[first][which], a):
        _, first, which = np.unique(a, axis=0, return_index=True, return_inverse=True)
    return a[first], which.reshape(-1)


def _set_order(sets: np.ndarray, which: np.ndarray) -> tuple:
    """The rows of `_distinct_rows` ordered by their set, and where each set's run starts and ends
    in that order: (order (m,), bounds, a list of len(sets) + 1)."""
    order = np.argsort(which, kind="stable")
    return order, np.searchsorted(which[order], np.arange(len(sets) + 1)).tolist()


def _set_members(sets: np.ndarray, which: np.ndarray, ordered: tuple | None = None):
    """For each distinct row of `_distinct_rows`: (the row, the indices of the rows equal to it, its
    number); `ordered`, `_set_order`'s result when the caller has it."""
    order, bounds = _set_order(sets, which) if ordered is None else ordered
    for j, c in enumerate(sets):
        yield c, order[bounds[j]:bounds[j + 1]], j


def _spd_solve(g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with g x = b for a stack of small symmetric positive definite g (m, k, k), b (m, k): a
    Cholesky factor, then the two triangular solves a row at a time across the stack.
    np.linalg.solve on such stacks runs a threaded LAPACK call a matrix, 10 to 100x slower on two
    busy cores."""
    low = np.linalg.cholesky(g)
    k = g.shape[1]
    y = np.empty_like(b)
    for i in range(k):
        y[:, i] = (b[:, i] - np.einsum("mj,mj->m", low[:, i, :i], y[:, :i])) / low[:, i, i]
    x = np.empty_like(b)
    for i in range(k - 1, -1, -1):
        x[:, i] = (y[:, i] - np.einsum("mj,mj->m", low[:, i + 1:, i], x[:, i + 1:])) / low[:, i, i]
    return x


# ---------------------------------------------------------------- shading (numpy)
# The relight's sun core: a light's SUN_CORE brightest directions are integrated exactly from each
# texel's visibility bits and normal (glossy texels: and GGX toward the camera, glossy.SunLobes),
# and the network integrates the rest of the light (docs/neural-status.md). Chosen on the training
# HDRIs: 16 took the default plane's worst rotation from 4.11% to 0.54%, and the glossy sphere's at
# roughness 0.2 from 3.26% to 1.35% (0.4: 3.19% to 0.76%). 0 turns it off.
SUN_CORE = 16
# Where the sun core's visibility comes from: "BITS", the bake's bits (every direction's:
# direction_res^2 / 32 floats a texel, exact), or "DECODED", the texel's own decoded function at
# the sun's directions snapped to the nearer of its two possible values, 0 or the exact
# cosine-weighted BRDF there (no storage beyond the latent; exact wherever the decoder's error
# there is under half that value, and at most twice the decoder's error elsewhere). Chosen on the
# training HDRIs (docs/neural-status.md, *The sun core from the latent*).
SUN_VISIBILITY = ("BITS", "DECODED")
SNAP = 0.5  # a decoded value above SNAP times the exact one reads as visible


def brightest(light, k: int) -> tuple:
    """(directions (j,), their radiance (j, 3)) of the k texels of largest luminance in `light`
    that hold any light (j <= k). A light rotated by R (lightcode.RotatedLight) gives its exact
    sun's splat, so the sky is never decoded for it."""
    sun = getattr(light, "sun", None)
    light = np.asarray(light if sun is None else sun, np.float32)
    lum = light @ envmap.LUMINANCE
    k = min(k, len(lum))
    top = np.argpartition(-lum, k - 1)[:k] if k < len(lum) else np.arange(len(lum))
    top = np.sort(top[lum[top] > 0])
    return top, light[top]


class SunCore:
    """The exact diffuse transport V max(0, n.w) / pi of every texel at a few directions: a light's
    brightest texels (its sun), which no few hundred basis maps resolve. The visibility bits are
    kept a direction at a time (each direction's bit over every texel, contiguous), so k directions
    read k short rows instead of k bits scattered over each texel's row. They are the bake's own
    bits: direction_res^2 / 32 floats a texel, as REFERENCE stores."""

    def __init__(self, bits: np.ndarray, normal: np.ndarray, n: int, rows: np.ndarray | None = None):
        """bits (texels, N^2 / 8) and normal (texels, 3): the bake's; rows, the texels to shade (all
        when None), taken from the bits only when the planes are first built."""
        self.n, self.m = n, len(bits) if rows is None else len(rows)
        normal = normal if rows is None else normal[rows]
        self.normal_t = np.ascontiguousarray(np.asarray(normal, np.float32).T)  # (3, m)
        self.dirs = sphere.texel_directions(n)
        self.planes = None
        self._bits, self._rows = bits, rows

    def _planes(self) -> np.ndarray:
        """(N^2, ceil(m / 8)) uint8: direction d's visibility over the texels, packed. Built at the
        first relight that needs it; a second thread racing it only builds the same array again."""
        if self.planes is None:
            bits = self._bits if self._rows is None else self._bits[self._rows]
            self.planes = linalg.transpose_bits(bits, self.n * self.n)
        return self.planes

    def radiance(self, dirs: np.ndarray, values: np.ndarray, block: int = 4096,
                 decoded: np.ndarray | None = None, planes: np.ndarray | None = None) -> np.ndarray:
        """(m, 3) sum_j T(w_j) L_j dOmega for directions `dirs` (texel indices) and their light.
        decoded: (j, m) the texels' decoded T at those directions, whose visibility is then the
        snapped one (SUN_VISIBILITY "DECODED") and the bits are never read. planes: visibility
        planes to read in place of the bake's (`snapped_planes`: the snapped visibility at every
        direction, worked out once).

        V is 0 below a texel's horizon (the bake traces only above it), so n.w needs no clamp. The
        texels are taken `block` at a time, so that each block's products stay in cache."""
        out = np.zeros((3, self.m), np.float32)
        if len(dirs) == 0:
            return out.T
        weights = np.ascontiguousarray(values.T * np.float32(sphere.texel_solid_angle(self.n) / np.pi))  # (3, j)
        at = self.dirs[dirs]
        rows = (self._planes() if planes is None else planes)[dirs] if decoded is None else None
        for a in range(0, self.m, block):  # block is a multiple of 8: whole bytes of the planes
            b = min(self.m, a + block)
            t = at @ self.normal_t[:, a:b]  # (j, b - a)
            if rows is None:  # T = V n.w / pi: visible where the decoded T is nearer n.w / pi than 0
                t *= snapped(decoded[:, a:b] * np.float32(np.pi), t)
            else:
                t *= np.unpackbits(rows[:, a // 8:(b + 7) // 8], axis=1, count=b - a)
            np.matmul(weights, t, out=out[:, a:b])
        return out.T  # a transposed view, as _add_rows adds

    def snapped_planes(self, decoded_at, group: int = 64) -> np.ndarray:
        """The snapped visibility (`radiance`'s with decoded values) at every direction, packed as
        `_planes` packs the bits: decoded_at(dirs) gives the texels' decoded T there, (j, m), a
        group of directions at a time."""
        planes = np.empty((self.n * self.n, -(-self.m // 8)), np.uint8)
        for g in range(0, self.n * self.n, group):
            dirs = np.arange(g, min(self.n * self.n, g + group))
            t = self.dirs[dirs] @ self.normal_t
            planes[dirs] = np.packbits(snapped(decoded_at(dirs) * np.float32(np.pi), t), axis=1)
        return planes


def snapped(decoded: np.ndarray, exact: np.ndarray) -> np.ndarray:
    """The visibility of a function V * exact read off its decoded values: 1 where `decoded` is
    above SNAP times `exact`, 0 elsewhere and wherever `exact` is not positive (below the horizon)."""
    return (decoded > np.float32(SNAP) * exact) & (exact > 0)


def sun_core_for(source):
    """A source's sun core: SunCore for a diffuse one (a bake, or its diffuse texels), and for
    glossy texels (GlossyTransport) glossy.SunLobes, which evaluates GGX toward the camera at the
    sun's directions; None for a source without visibility bits."""
    glossy = getattr(source, "glossy", None)
    if glossy is not None:
        from .glossy import SunLobes

        return SunLobes(glossy)
    if isinstance(source, DiffuseRows):
        return SunCore(source.bake.visibility_bits, source.bake.normal, source.direction_res, source.active)
    bits = getattr(source, "visibility_bits", None)
    return None if bits is None else SunCore(bits, source.normal, source.direction_res)


class NeuralShader:
    """shade(light (N^2, 3)) -> (n_texels, 3): one projection of the light on [U, Phi] and one dot
    product per texel with the cached [z, h(z)], plus the exact cores. `source` is a BakeResult,
    its DiffuseRows or a GlossyTransport."""

    method = "NEURAL"

    def __init__(self, source, model: SceneModel, latents: np.ndarray | None = None, sun_core: int = SUN_CORE,
                 sun_visibility: str = "BITS"):
        if model.direction_res != source.direction_res:
            raise InputError(f"the neural model works at direction_res {model.direction_res}, the bake at "
                             f"{source.direction_res}: train again")
        self.source = source
        self.model = model
        self.n = source.direction_res
        # a relight integrates the light's `sun_core` brightest texels exactly (SunCore, or
        # glossy.SunLobes for glossy texels); the attribute may change between relights, the terms stay
        self.sun_core = int(sun_core)
        # and reads its visibility from the bake's bits or from the decoded latent (SUN_VISIBILITY);
        # a shade-time setting too
        self.sun_visibility = sun_visibility
        self._sun_bits()  # a setting it does not know is refused here, and again at a relight
        self._sun = sun_core_for(source)
        # decoded_planes(), at the first relight that needs them (lazy_planes; else where the
        # caller builds them: Blender's viewport, in a worker); a dict, so that the copies a shade
        # makes of these terms (operators/shade.py: each with its own source) share them
        self._derived: dict = {}
        self.lazy_planes = True
        if latents is None:
            latents = encode_source(source, model)
        if latents.shape != (source.n_texels, LATENT_SIZE):
            raise InputError(f"latents have shape {latents.shape}, the bake needs ({source.n_texels}, {LATENT_SIZE})")
        self.latents = np.asarray(latents, np.float32)
        omega = np.float32(sphere.texel_solid_angle(self.n))
        # glossy texels seen from behind reflect nothing toward the camera (GlossyTransport.facing):
        # their terms are 0, as their functions are, and the network skips them
        seen = getattr(source, "facing", None)
        if seen is None or seen.all():
            coeffs = np.concatenate([self.latents, model.residual_features(self.latents)], axis=1) * omega
        else:
            coeffs = np.zeros((source.n_texels, LATENT_SIZE + model.features), np.float32)
            z = self.latents[seen]
            coeffs[seen] = np.concatenate([z, model.residual_features(z)], axis=1) * omega
        # [U, Phi] stored transposed, (192 + K, N^2): the light's projection on it is then a product
        # of a contiguous matrix by three columns (linalg.DenseRows.project)
        self.basis_t = np.ascontiguousarray(np.concatenate([model.basis, model.phi], axis=1).T, np.float32)
        self.core = self.core_weights = None
        self._core_groups = None  # (sets, bounds, sorted weights, where each texel's sum lies)
        self._core_rows = None  # or the texels' weights a texel at a time (linalg.SparseRows)
        # the relight's dot products skip the texels whose terms are all 0 (seen from behind), and
        # read large terms in 16-bit fixed point (linalg.DenseRows)
        self.dense = linalg.DenseRows(coeffs)
        del coeffs
        if model.core:  # exact against the terms as the relight reads them
            self.core, self.core_weights = self._core_terms(source, model.core, omega, self.dense.take)
            if self._core_groups is None:
                self._core_rows = linalg.SparseRows(self.core_weights, self.core)
        self._half = None
        self._r_cache: dict = {}  # lightcode.RotatedLight.project's basis K P, per rotation model

    @property
    def floats_used(self) -> int:
        """Storage a texel: the latent; a lobe core's visibility bits at its directions (32 a float;
        the directions come from the geometry and the camera); with a sun core that reads the bits,
        every direction's visibility bit (the bake's, as REFERENCE stores). A sun core decoded from
        the latent stores nothing more."""
        bits = self.sun_core and self._sun is not None and self._sun_bits()
        return LATENT_SIZE + -(-self.model.core // 32) + (self.n * self.n // 32 if bits else 0)

    def _sun_bits(self) -> bool:
        """Whether the sun core reads the bake's bits (True) or the decoded latent."""
        if self.sun_visibility not in SUN_VISIBILITY:
            raise InputError(f"sun visibility {self.sun_visibility!r}: use one of {', '.join(SUN_VISIBILITY)}")
        return self.sun_visibility == "BITS"

    def _sun_terms(self, light):
        """(directions, radiance) of the light's sun core, or None."""
        if not self.sun_core or self._sun is None:
            return None
        dirs, values = brightest(light, self.sun_core)
        return (dirs, values) if len(dirs) else None

    def sun_radiance(self, dirs: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(n_texels, 3): the sun core's exact part, with the visibility from the bits or decoded:
        read off `decoded_planes`, as the bits are read, or where those are not worked out and
        `lazy_planes` is False, off the texels' decoded values at the sun's directions alone (the
        same visibility, about 10 ms more a 256^2 relight)."""
        if self._sun_bits():
            return self._sun.radiance(dirs, values)
        planes = self.decoded_planes(build=self.lazy_planes)
        if planes is None:
            return self._sun.radiance(dirs, values, decoded=self.decoded_at(dirs))
        return self._sun.radiance(dirs, values, planes=planes)

    def decoded_planes(self, build: bool = True) -> np.ndarray | None:
        """The sun core's visibility off the decoded latent (SUN_VISIBILITY "DECODED") at every
        direction, packed a direction at a time as the bake's transposed bits are, so that a
        relight reads its sun's rows as it reads the bits, at the same cost. Worked out once
        (build=False: None until then) and kept: `decoded_at` over every direction, a full decode
        of every texel (about 1 s at 256^2 texels and 32^2 directions, 4-4.5 s at 64^2; glossy
        texels also evaluate GGX at every direction). Nothing is stored: they follow from the
        latent, and take as much memory as the bits' transposed copy (N^2 m / 8 bytes). None
        without a sun core. Copies of these terms share them (`_derived`), as long as they hold
        the same terms, lobe core and sun core."""
        if self._sun is None:
            return None
        # keyed by what they are made of, which is kept with them, so no other object takes its id
        made_of = (self._sun, self.dense, self.core_weights)
        key = ("decoded_planes",) + tuple(map(id, made_of))
        held = self._derived.get(key)
        if held is not None:
            return held[-1]
        if not build:
            return None
        # a second thread racing this one only builds the same array again
        planes = self._sun.snapped_planes(self.decoded_at)
        self._derived[key] = made_of + (planes,)
        return planes

    def planes_wanted(self) -> bool:
        """Whether a relight would read decoded_planes that are not worked out yet (the live pass
        builds them off the UI thread)."""
        return bool(self.sun_core) and self._sun is not None and not self._sun_bits() \
            and self.decoded_planes(build=False) is None

    def decoded_at(self, dirs: np.ndarray) -> np.ndarray:
        """(j, n_texels) float32: every texel's function at directions `dirs` (sorted texel indices)
        as this shader decodes it: D(z) from the cached terms (in float32, or their 16-bit codes
        where the fp32 relight reads those; a half-precision relight too), and exact at the
        texel's lobe core directions. One (192 + K) x j product a texel: a relight reads
        `decoded_planes` instead, which hold these values' snap at every direction. (Folding
        these columns into the relight's own product, so the terms are read once, measured no
        faster at 256^2 texels, before the planes: this product is compute bound.)"""
        omega = np.float32(sphere.texel_solid_angle(self.n))
        products = self.dense.dot(self.basis_t[:, dirs])  # (m, j): D(z) omega
        dec = np.array(products.T, np.float32, order="C")  # (j, m), a copy the core's weights add to
        if self.core is not None:  # the core's weights make it exact there: T omega - D(z) omega
            sun = np.zeros(self.n * self.n, bool)
            sun[dirs] = True
            texel, slot = np.nonzero(sun[self.core])
            # a texel's core directions are distinct, so no (direction, texel) pair comes twice
            dec[np.searchsorted(dirs, self.core[texel, slot]), texel] += self.core_weights[texel, slot]
        dec /= omega
        return dec

    @property
    def basis(self) -> np.ndarray:
        """[U, Phi], (N^2, 192 + K)."""
        return self.basis_t.T

    @property
    def coeffs(self) -> np.ndarray:
        """Every texel's cached terms [z, h(z)] times the texel solid angle, as the relight reads them
        (16-bit codes decoded where they are large), (n_texels, 192 + K)."""
        return self.dense.full()

    def _core_terms(self, source, size: int, omega, terms, chunk: int = 512) -> tuple:
        """Each texel's core directions and the weights that make its decoded function exact there:
        (T - D(z)) at the core, times the texel solid angle. D(z) is read at the core only: the
        core's rows of [U, Phi] ((k, 192 + K) a texel) times the texel's terms as the relight reads
        them (`terms(texels)`, linalg.DenseRows.take), so the sum is exact there. Where texels
        share their core's directions (16 or more a set on average), one product a set; else the
        rows are gathered a texel at a time."""
        core, exact = source.core(0, source.n_texels, size)
        core = np.asarray(core, np.intp)  # take's own index type
        weights = exact * omega
        # texels seen from behind have no terms and no exact values: their weights stay 0
        seen = getattr(source, "facing", None)
        seen = np.arange(source.n_texels) if seen is None else np.nonzero(seen)[0]
        basis = np.ascontiguousarray(self.basis_t.T)  # (N^2, 192 + K): a direction's row is contiguous
        sets, which = _distinct_rows(core[seen])
        if SHARED_SET_ROWS * len(sets) <= len(seen):
            ordered = _set_order(sets, which)
            for c, idx, _ in _set_members(sets, which, ordered):
                weights[seen[idx]] -= terms(seen[idx]) @ basis[c].T
            self._group_core(weights, seen, sets, ordered)
            return core, weights
        rows = np.empty((min(chunk, len(seen)), core.shape[1], basis.shape[1]), np.float32)  # reused
        for a in range(0, len(seen), chunk):
            at = seen[a:a + chunk]
            rows_b = np.take(basis, core[at], axis=0, out=rows[:len(at)], mode="clip")
            weights[at] -= (rows_b @ terms(at)[:, :, None])[:, :, 0]  # D(z) omega at the core
        return core, weights

    def _group_core(self, weights, seen, sets, ordered) -> None:
        """Keep the weights of texels that share a core's directions together, so that a relight
        sums a set's texels in one product with the light at its k directions (`core_radiance`).
        The sets (`ordered`: `_set_order`'s) are batched by size: each set's rows padded with
        zeros to the next power of two, and every set of one padded size stacked into one
        (sets, size, k) array, so that a relight runs one batched product a size (a dozen on a
        plane at 256^2 texels) rather than one a set (657 there), for 1.4 times the rows."""
        order, bounds = ordered
        sizes = np.diff(bounds)
        padded_size = 1 << np.ceil(np.log2(np.maximum(sizes, 1))).astype(np.int64)
        sorted_weights = weights[seen[order]]  # a set after another
        position = np.empty(len(seen), np.intp)  # each sorted row's place in the batched layout
        batches, offset = [], 0
        for size in np.unique(padded_size):
            members = np.nonzero(padded_size == size)[0]
            w = np.zeros((len(members), size, weights.shape[1]), np.float32)
            for i, s in enumerate(members):
                a, b = bounds[s], bounds[s + 1]
                w[i, :b - a] = sorted_weights[a:b]
                position[a:b] = offset + i * size + np.arange(b - a)
            batches.append((np.asarray(sets, np.intp)[members], w, offset))
            offset += w.shape[0] * w.shape[1]
        where = np.full(len(weights), offset, np.intp)  # texels seen from behind: the zero row at the end
        where[seen[order]] = position
        self._core_groups = (batches, offset, where)

    def core_radiance(self, light: np.ndarray) -> np.ndarray:
        """(n_texels, 3): the lobe cores' exact part of the integral, sum_j w_j L(core_j).

        Where texels share their core's directions (`_group_core`), each set's texels are summed in
        one product with the light at the set's directions, the sets of one padded size in one
        batched product: at 256^2 texels on a plane (657 sets, 12 sizes) 1.2-1.3 ms, against
        1.9-2.0 ms a set at a time (benchmarks/interleaved.py cores) and 5.7 ms a texel at a
        time. Otherwise a sparse relight a texel at a time (`linalg.SparseRows`: texels seen from
        behind skipped, each light texel gathered as one 16-byte element)."""
        if self._core_groups is None:
            return self._core_rows.dot(light)
        padded = np.zeros((len(light), 4), np.float32)
        padded[:, :3] = light
        batches, rows, where = self._core_groups
        sums = np.empty((rows + 1, 4), np.float32)
        sums[-1] = 0.0
        for sets, w, offset in batches:  # (sets, size, k) @ (sets, k, 4): the light at each set's directions
            np.matmul(w, padded[sets], out=sums[offset:offset + w.shape[0] * w.shape[1]].reshape(w.shape[0], -1, 4))
        # back to texel order, a texel's 4 floats gathered as one element
        return sums.view(np.complex128)[:, 0].take(where, mode="clip").view(np.float32).reshape(-1, 4)[:, :3]

    def shade(self, light, dtype=np.float32):
        """dtype float16 or "bfloat16" runs inference as half-precision hardware does: the cached
        terms, the basis and the light are stored in that precision, and the products accumulate
        in fp32 (tensor cores, AVX512-BF16). The cached terms are divided by their peak, and the
        light's bright texels and the rest by theirs (the scales kept outside, like the latents'
        own), so a 3.5e4 sun or 1e6 radiance never overflows and a dim sky beside it never flushes
        to zero."""
        scaled = _scaled_down(light)
        if scaled is not None:  # a light near float32's limit, relit at 2^-e of itself (exact)
            dim, exponent = scaled
            with np.errstate(over="ignore"):  # a result past float32 is refused by bases.check_finite
                return np.ldexp(self.shade(dim, dtype), exponent).astype(np.float32, copy=False)
        # a light rotated by R (lightcode.RotatedLight) projects itself without decoding the sky
        project = getattr(light, "project", None) if dtype == np.float32 else None
        if project is None:
            light = np.asarray(light, np.float32)
        if light.shape != (self.n * self.n, 3):
            raise InputError(f"light map has shape {light.shape}, the bake needs ({self.n * self.n}, 3)")
        if project is None and not np.isfinite(light).all():  # every precision alike, none hiding it
            raise InputError("the light map holds NaN or infinite radiance: clean it first (envmap.sanitize)")
        sun = self._sun_terms(light)
        if dtype == np.float32:
            # the network integrates the light less its sun core, which is taken out before the
            # projection: projected whole and subtracted after, a 1e6 sun's rounding in float32 would
            # swallow a dim sky's share (the shadowed texels' whole light)
            lit = light
            if sun is not None and project is None:
                lit = np.array(light, np.float32)
                lit[sun[0]] -= sun[1]
            code = (self.dense.project(self.basis_t, lit) if project is None
                    else project(self.basis_t, self._r_cache, without=sun))
            out = self.dense.dot(code)
            if self.core is not None:  # the lobe cores, from the map (R's output decoded: one cached product)
                if project is not None:
                    lit = np.asarray(light, np.float32)
                    if sun is not None:  # less the sun core's light, which the sun core integrates whole
                        lit = np.array(lit, np.float32)
                        lit[sun[0]] -= sun[1]
                _add_rows(out, self.core_radiance(lit))
            if sun is not None:
                _add_rows(out, self.sun_radiance(*sun))
            return linalg.tinted(self.source.albedo, out)
        if sun is not None:
            light = np.array(light, np.float32)
            light[sun[0]] -= sun[1]
        key = "bfloat16" if dtype == "bfloat16" else np.dtype(dtype).name
        if self._half is None or self._half[0] != key:
            terms = self.dense.values  # the texels seen from behind left out, as in fp32
            c = float(np.abs(terms).max(initial=0.0)) or 1.0
            b = float(np.abs(self.basis).max()) or 1.0
            self._half = (key, _quantise(terms / c, key), _quantise(self.basis / b, key), c * b)
        _, coeffs, basis, cb = self._half
        # the light in two parts, each with its own scale: the bright texels (a sun) and the rest.
        # One scale for both would push a dim sky under half precision's smallest values whenever
        # a sun 1e4 brighter shares the map (and a sun below the horizon leaves only the sky).
        # Their codes stay apart too, each stored in half under its own scale: summed into one code,
        # a sun's share (large even where it is below the horizon and cancels in the texels' sums)
        # would push the sky's under half precision's smallest values, and a texel would keep only
        # the sun's cancelling terms.
        peak = float(np.max(np.abs(light))) or 1.0
        bright = np.where(np.abs(light) > peak * 2.0 ** -8, light, np.float32(0))
        codes, scales = [], []
        for part in (bright, light - bright):
            scale = float(np.max(np.abs(part)))
            if scale > 0:  # products in fp32 (the accumulator), inputs in half
                proj = (basis.T @ _quantise(part / np.float32(scale), key)) * np.float32(scale)
                ps = float(np.max(np.abs(proj))) or 1.0
                codes.append(_quantise(proj / np.float32(ps), key))
                scales.append(ps)
        out = np.zeros((self.dense.n_rows, 3), np.float32)
        if codes:  # the layer's outputs, one a part (3 columns each), then in fp32 with their scales
            parts = self.dense.scatter(linalg.tall_skinny(coeffs, np.concatenate(codes, axis=1)))
            for i, ps in enumerate(scales):
                out += parts[:, 3 * i:3 * i + 3] * np.float32(ps * cb)
        if self.core is not None:  # the lobe cores' k-term sums stay in fp32
            _add_rows(out, self.core_radiance(light))
        if sun is not None:  # so does the sun core
            _add_rows(out, self.sun_radiance(*sun))
        return linalg.tinted(self.source.albedo, out)


def _scaled_down(light):
    """(light * 2^-e, e) for a light brighter than bases.LIGHT_SCALE_ABOVE, else None: NEURAL's
    projections and its cores' sums run through terms many times the light, which near float32's
    limit (1e38) overflow, as the baselines' did (bases.BasisShader.shade; docs/robustness.md).
    A light rotated by R is judged by its sun's splat, its brightest part, and decoded only then."""
    from .bases import LIGHT_SCALE_ABOVE

    probe = getattr(light, "sun", light)
    probe = np.asarray(probe)
    peak = float(np.max(np.abs(probe))) if probe.size else 0.0
    if not peak > LIGHT_SCALE_ABOVE:  # NaN too: refused by shade's own check
        return None
    exponent = math.frexp(peak)[1]
    return np.ldexp(np.asarray(light, np.float32), -exponent).astype(np.float32), exponent


def _add_rows(out: np.ndarray, add: np.ndarray) -> None:
    """out += add for (m, 3) arrays, iterated in the layout of `out`'s transpose: the products
    (linalg.tall_skinny) return the transposed view of a (3, m) array, and the core sums summed a
    set at a time are a strided view of (m, 4) rows. So added, the plane's 256^2 texels take
    0.09 ms instead of 0.76."""
    out.T[...] += add.T


def _quantise(x: np.ndarray, precision: str) -> np.ndarray:
    """Round float32 values to float16 or bfloat16 and back (fp32 arrays holding half values)."""
    x = np.ascontiguousarray(x, np.float32)
    if precision == "float16":
        return x.astype(np.float16).astype(np.float32)
    if precision == "bfloat16":  # round to nearest even on the top 16 bits of the fp32 pattern
        bits = x.view(np.uint32)
        rounded = (bits + np.uint32(0x7FFF) + ((bits >> np.uint32(16)) & np.uint32(1))) & np.uint32(0xFFFF0000)
        return rounded.view(np.float32)
    raise InputError(f"unknown precision {precision!r}: float32, float16 or bfloat16")


def encode_source(source, model: SceneModel, chunk: int = 2048) -> np.ndarray:
    """Every texel's function -> its latent (n_texels, 192)."""
    z = np.empty((source.n_texels, LATENT_SIZE), np.float32)
    projector = projector_for(model.basis) if model.core else None
    for a in range(0, source.n_texels, chunk):
        b = min(source.n_texels, a + chunk)
        if model.core:  # a glossy source works the cores out with the rows
            rows = source.transport(a, b, core=model.core)
            z[a:b] = model.latents(rows, source.core(a, b, model.core)[0], projector)
        else:
            z[a:b] = model.latents(source.transport(a, b), None, projector)
    return z


# ---------------------------------------------------------------- latent textures (OpenEXR)
# The largest latent a latent file may hold. A latent is a texel's transport row projected on
# the model's orthonormal basis, so it is at most the row's norm: N (256 at most) times the row's
# largest entry, which is 1/pi for a diffuse texel and, for a glossy one at the roughness floor
# even at a grazing view, GGX's peak of about 1e5. A value past 1e15 comes from no bake: such a
# file was damaged or edited, and its texels would shade wrong without a word (a latent of 1e30
# shades its texel at about 1e28).
LATENT_MAX = 1e15


def latent_channels() -> list[str]:
    return [f"z{i:03d}" for i in range(LATENT_SIZE)]


def write_latents(path: str, bake, latents: np.ndarray, model: SceneModel) -> None:
    """(n_texels, 192) latents -> a texture_size^2 float EXR, one channel per latent entry plus A
    (coverage), row 0 at the top; header: format version, model hash, direction_res, latent shape."""
    import OpenEXR

    s = bake.texture_size
    img = np.zeros((s * s, LATENT_SIZE + 1), np.float32)
    img[bake.texel_index, :LATENT_SIZE] = latents
    img[bake.texel_index, LATENT_SIZE] = 1.0
    img = img.reshape(s, s, -1)[::-1]
    channels = {name: np.ascontiguousarray(img[..., i]) for i, name in enumerate(latent_channels())}
    channels["A"] = np.ascontiguousarray(img[..., LATENT_SIZE])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "nbf_format_version": LATENT_FORMAT, "nbf_model_hash": model.hash, "nbf_kind": model.kind,
              "nbf_direction_res": int(model.direction_res),
              "nbf_latent_shape": "x".join(map(str, LATENT_SHAPE)), "nbf_object": bake.object_name,
              "nbf_source_hash": model.source_hash}
    with io.atomic_path(path) as tmp:
        io.write_exr_checked(tmp, header, channels, path)


def read_latents(path: str, bake, model: SceneModel) -> np.ndarray:
    """The latents of `bake`'s texels from a file written by `write_latents`; refuses files of
    another format version, model, direction_res or latent shape with a one-line error."""
    try:
        import OpenEXR
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("the OpenEXR module is missing: install it from the NBF preferences") from e
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise InputError(f"no latent texture at {path}: run Encode first")
    try:
        with io.quiet_output(), OpenEXR.File(path) as f:
            h = f.header()
            channels = f.channels()
            version = h.get("nbf_format_version")
            if version != LATENT_FORMAT:
                raise InputError(f"{name} has latent format {version!r}, this version reads {LATENT_FORMAT}: encode again")
            if h.get("nbf_latent_shape") != "x".join(map(str, LATENT_SHAPE)):
                raise InputError(f"{name} holds latents of shape {h.get('nbf_latent_shape')!r}, not 3x8x8: encode again")
            if h.get("nbf_model_hash") != model.hash:
                raise InputError(f"{name} was encoded by another model ({h.get('nbf_model_hash')}, the current one is "
                                 f"{model.hash}): encode again")
            if h.get("nbf_source_hash") != model.source_hash:
                raise InputError(f"{name} was encoded for another bake or camera: encode again")
            if h.get("nbf_direction_res") != model.direction_res:
                raise InputError(f"{name} is at direction_res {h.get('nbf_direction_res')}, the model at "
                                 f"{model.direction_res}: encode again")
            missing = [c for c in latent_channels() if c not in channels]
            if missing:
                raise InputError(f"{name} lacks {len(missing)} latent channels: encode again")
            stack = np.stack([channels[c].pixels for c in latent_channels()], axis=-1)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"cannot read {name} as OpenEXR: {e}; encode again") from e
    s = bake.texture_size
    if stack.shape[:2] != (s, s):
        raise InputError(f"{name} is {stack.shape[1]}x{stack.shape[0]}, the bake {s}x{s}: encode again")
    z = np.ascontiguousarray(stack[::-1].reshape(s * s, LATENT_SIZE)[bake.texel_index], np.float32)
    # A NaN, an Inf or an absurd value in a latent would shade NaN or garbage without a word
    # (docs/robustness.md): such a file was edited or damaged, not written by Encode.
    bad = ~np.isfinite(z) | (np.abs(z) > LATENT_MAX)
    if np.any(bad):
        raise InputError(f"{name} holds {int(np.count_nonzero(bad.any(axis=1)))} latent(s) that are not finite "
                         f"or past {LATENT_MAX:g}: it is damaged, encode again")
    return z


# ---------------------------------------------------------------- fitting (torch; the training worker)
def _sample_rows(source, count: int, rng, chunk: int = 2048, core: int = 0) -> tuple:
    """(rows, their core directions or None) of `count` random texels."""
    n = source.n_texels
    keep = np.sort(rng.choice(n, size=min(count, n), replace=False))
    rows, cores = [], []
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        sel = keep[(keep >= a) & (keep < b)]
        if len(sel):
            rows.append(source.transport(a, b)[sel - a])
            if core:
                cores.append(source.core(a, b, core)[0][sel - a])
    return np.concatenate(rows), (np.concatenate(cores) if core else None)


def fit(source, kind: str = "diffuse", config: FitConfig | None = None, checkpoint: str | None = None,
        progress=None, cancelled=None, source_hash: str = "") -> SceneModel:
    """Fit the scene model to `source`'s functions; resumes from `checkpoint` when it holds the same
    run (same config and source), saves it every `checkpoint_every` epochs and on cancel.

    progress(dict) is called once an epoch; cancelled() is checked between batches.
    """
    import torch

    from . import bases

    config = config or FitConfig()
    if source.n_texels == 0:
        raise InputError(f"no {kind} texels to train on")
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    torch.manual_seed(config.seed)
    t0 = time.perf_counter()
    n = source.direction_res
    pca = bases.PCAShader(source, LATENT_SIZE)
    basis = np.zeros((n * n, LATENT_SIZE), np.float32)
    basis[:, :pca.basis.shape[1]] = pca.basis  # fewer texels or directions than 192: zero columns
    # glossy rows keep their lobe cores exactly (the shader adds them): the latent and the decoder
    # fit the rest of each row, and the loss ignores the cores
    core_size = min(config.glossy_core, n * n) if kind == "glossy" and hasattr(source, "core") else 0
    rows, core = _sample_rows(source, config.max_rows, np.random.default_rng(config.seed), core=core_size)
    z = rows @ basis if core is None else masked_latents(rows, basis, core)
    resid = rows - z @ basis.T
    if core is not None:
        np.put_along_axis(resid, core, 0.0, axis=1)
    zscale = np.maximum(z.std(axis=0), 1e-6 * max(float(z.std(axis=0).max()), 1e-30)).astype(np.float32)
    rscale = float(np.sqrt(np.mean(resid.astype(np.float64) ** 2))) or 1.0
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")  # CUDA when there is one
    zt = torch.from_numpy(z / zscale).to(dev)
    rt = torch.from_numpy(resid / np.float32(rscale)).to(dev)
    ct = None if core is None else torch.from_numpy(core.astype(np.int64)).to(dev)

    hidden = config.glossy_hidden if kind == "glossy" else config.hidden
    width = [LATENT_SIZE] + [hidden] * config.layers
    mlp = []
    for i in range(config.layers):
        lin = torch.nn.Linear(width[i], width[i + 1])
        bound = 1.0 / width[i] if i == 0 else math.sqrt(6.0 / width[i]) / config.w0  # SIREN
        torch.nn.init.uniform_(lin.weight, -bound, bound)
        torch.nn.init.uniform_(lin.bias, -bound, bound)
        mlp.append(lin.to(dev))
    head = torch.nn.Linear(hidden, config.features).to(dev)
    phi = torch.nn.Parameter(torch.zeros(n * n, config.features, device=dev))  # starts exactly at PCA
    params = [p for m in mlp + [head] for p in m.parameters()] + [phi]

    def forward(x):
        for lin in mlp:
            x = torch.sin(config.w0 * lin(x))
        return head(x) @ phi.T

    base_info = _start_from_base(config, kind, hidden, n, basis, zscale, z, mlp + [head], phi, rscale, forward,
                                 zt, rt, ct) if config.base else {"used": False, "reason": "base off"}
    opt = torch.optim.Adam(params, lr=config.lr, betas=config.betas)
    run_key = hashlib.sha256(json.dumps([asdict(config), source_hash, kind, n,
                                         base_info.get("used") and base_info["hash"]]).encode()).hexdigest()[:16]
    epoch, history, discarded = 0, [], None
    if checkpoint and os.path.isfile(checkpoint):
        epoch, history, discarded = _load_fit_checkpoint(checkpoint, run_key, params, opt)
    resumed = epoch > 0

    def snapshot():
        """Weights, Adam moments, epoch and history at an epoch boundary (what a checkpoint holds:
        a cancel mid-epoch saves the last boundary, so a resumed run replays no batch)."""
        moments = {i: {k: v.detach().cpu().clone() for k, v in opt.state[p].items()} for i, p in enumerate(params)
                   if p in opt.state}
        return [p.detach().cpu().clone() for p in params], moments, epoch, list(history)

    def save(state):
        if checkpoint:
            _save_fit_checkpoint(checkpoint, run_key, *state)

    boundary = snapshot()
    rows_n = len(zt)
    norm = float(np.linalg.norm(rows))

    def left(mse):  # the residual's norm left after the fit, relative to the functions' norm (0 of none)
        return math.sqrt(mse * resid.size) * rscale / norm if norm > 0 else 0.0
    while epoch < config.epochs:
        for g in opt.param_groups:
            g["lr"] = config.lr * config.decay ** (epoch // config.decay_epochs)
        perm = torch.randperm(rows_n, generator=torch.Generator().manual_seed(config.seed * 100_003 + epoch))
        total = 0.0
        for a in range(0, rows_n, config.batch):
            if cancelled is not None and cancelled():
                save(boundary)
                raise Cancelled(f"training cancelled at epoch {epoch}" + (f"; it resumes from {checkpoint}" if checkpoint else ""))
            idx = perm[a:a + config.batch].to(dev)
            pred = forward(zt[idx])
            if ct is not None:  # the cores are exact in the shader: no loss there
                pred = pred.scatter(1, ct[idx], 0.0)
            loss = torch.mean((pred - rt[idx]) ** 2)
            value = float(loss.detach())
            if not math.isfinite(value) or (history and value > config.explode_factor * max(history[0], 1e-12)):
                if resumed:
                    # A run resumed from a checkpoint that diverges would diverge the same way at
                    # every Train, for ever (docs/robustness.md): the checkpoint is discarded, and
                    # the run starts afresh (its seed makes it the uninterrupted run).
                    _discard(checkpoint)
                    again = None if os.path.exists(checkpoint) else checkpoint  # one that stays is not resumed
                    model = fit(source, kind, config, again, progress, cancelled, source_hash)
                    model.info["checkpoint_discarded"] = (f"it diverged when resumed at epoch {epoch} "
                                                          f"(loss {value:.3g})")
                    return model
                with torch.no_grad():
                    for p, q in zip(params, boundary[0]):
                        p.copy_(q)
                raise TrainingDiverged(f"training diverged at epoch {epoch} (loss {value:.3g}); nothing is saved "
                                       "from it, the last checkpoint and earlier models are kept")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += value * len(idx)
        epoch += 1
        history.append(total / rows_n)
        boundary = snapshot()
        if epoch % config.checkpoint_every == 0 or epoch == config.epochs:
            save(boundary)
        if progress is not None:
            progress({"epoch": epoch, "epochs": config.epochs, "fraction": epoch / config.epochs,
                      "loss": history[-1], "relative_residual": left(history[-1]),
                      "seconds": round(time.perf_counter() - t0, 2)})
    layers = [(m.weight.detach().cpu().numpy().copy(), m.bias.detach().cpu().numpy().copy()) for m in mlp]
    layers.append((head.weight.detach().cpu().numpy().copy(), head.bias.detach().cpu().numpy().copy()))
    if base_info.get("start_loss") is not None:
        base_info["start_relative_residual"] = left(base_info.pop("start_loss"))
    info = {"epochs": epoch, "rows": int(rows_n), "core": core_size, "pca_relative_residual": left(1.0),
            "base": base_info,
            "relative_residual": left(history[-1]) if history else None,
            "fit_seconds": round(time.perf_counter() - t0, 2), "config": asdict(config)}
    if discarded:
        info["checkpoint_discarded"] = discarded
    return SceneModel(n, kind, basis, zscale, layers, (phi.detach().cpu().numpy() * np.float32(rscale)).copy(), config.w0,
                      source_hash, info, core_size)


def _start_from_base(config, kind, hidden, n, basis, zscale, z, linears, phi, rscale, forward, zt, rt, ct) -> dict:
    """Load the shipped transport base into a fit's layers and Phi (transport_base.py), its
    correction scaled by its least-squares gain on the fit's rows, so the start is never worse
    than PCA. Where that lowers the start's loss by less than transport_base.MIN_START_DROP, the
    fit keeps its own initialisation (PCA, Phi = 0) instead. -> what the fit's info records: used,
    the base's hash, gain, start loss, or why it was not used."""
    import torch

    from . import transport_base

    try:
        base = transport_base.load(kind)
    except InputError as e:  # a damaged install: train without the base, and say why
        return {"used": False, "reason": str(e)}
    reason = transport_base.compatible(base, kind, hidden, config.layers, config.features, config.w0)
    if reason:
        return {"used": False, "reason": reason}
    layers, phi0 = transport_base.start_from_base(base, basis, zscale, z, n)
    own = [(lin.weight.detach().clone(), lin.bias.detach().clone()) for lin in linears]
    with torch.no_grad():
        for lin, (w, b) in zip(linears, layers):
            lin.weight.copy_(torch.from_numpy(w))
            lin.bias.copy_(torch.from_numpy(b))
        phi.copy_(torch.from_numpy(phi0 / np.float32(rscale)))
        num = den = 0.0
        for a in range(0, len(zt), 1024):  # 64 MB of rows at a time at 128^2 directions
            c = forward(zt[a:a + 1024])
            if ct is not None:
                c = c.scatter(1, ct[a:a + 1024], 0.0)
            num += float(torch.sum(c.double() * rt[a:a + 1024].double()))
            den += float(torch.sum(c.double() ** 2))
        gain = max(num / den, 0.0) if den > 0 else 0.0
        phi.mul_(gain)
    # the loss at the start against PCA's (mean r^2): mean of (gain c - r)^2 = (|r|^2 - gain^2 |c|^2) / size
    total = float(torch.sum(rt.double() ** 2))
    drop = gain * gain * den / total if total > 0 else 0.0
    if drop < transport_base.MIN_START_DROP:
        with torch.no_grad():  # its weights would only replace SIREN's initialisation: keep that
            for lin, (w, b) in zip(linears, own):
                lin.weight.copy_(w)
                lin.bias.copy_(b)
            phi.zero_()
        return {"used": False, "hash": base.hash, "gain": gain, "start_drop": drop,
                "reason": f"the base lowers the start's loss by {drop:.2%}, under {transport_base.MIN_START_DROP:.0%}: "
                          "the fit starts at PCA"}
    return {"used": True, "hash": base.hash, "gain": gain, "start_drop": drop,
            "start_loss": (total - gain * gain * den) / max(rt.numel(), 1)}


def _save_fit_checkpoint(path, run_key, weights, moments, epoch, history) -> None:
    from safetensors.torch import save_file

    tensors = {f"param{i}": w.contiguous() for i, w in enumerate(weights)}
    for i, st in moments.items():
        for k in ("exp_avg", "exp_avg_sq", "step"):
            if k in st:
                tensors[f"opt{i}.{k}"] = st[k].contiguous()
    meta = {"format": "nbf-fit-checkpoint-1", "run": run_key, "epoch": str(epoch), "history": json.dumps(history)}
    with io.atomic_path(path) as tmp:
        save_file(tensors, tmp, metadata=meta)


def is_fit_checkpoint(path: str) -> bool:
    """Whether `path` is a checkpoint `fit` wrote (of any run)."""
    from safetensors import safe_open

    try:
        with safe_open(path, framework="numpy") as f:
            return (f.metadata() or {}).get("format") == "nbf-fit-checkpoint-1"
    except Exception:  # noqa: BLE001 - anything safetensors cannot read is not one
        return False


def _discard(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass  # gone already; a file that stays is overwritten by the run's next checkpoint


def _load_fit_checkpoint(path, run_key, params, opt):
    """-> (epoch, history, why it was discarded or None); a checkpoint of another run or an
    unreadable one starts afresh. One of this run holding a NaN or an Inf (in its weights, Adam's
    moments or its loss history) is discarded: resumed, every Train would diverge at its first
    batch, for ever (docs/robustness.md)."""
    import torch
    from safetensors import safe_open

    try:
        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
            if meta.get("format") != "nbf-fit-checkpoint-1" or meta.get("run") != run_key:
                return 0, [], None
            t = {k: f.get_tensor(k) for k in f.keys()}
            history = json.loads(meta["history"])
    except Exception:
        return 0, [], None
    finite = all(bool(torch.isfinite(v).all()) for v in t.values()) and all(
        isinstance(h, (int, float)) and math.isfinite(h) for h in history)
    if not finite:
        _discard(path)
        return 0, [], "its weights or loss are not finite (NaN or Inf)"
    with torch.no_grad():
        for i, p in enumerate(params):
            p.copy_(t[f"param{i}"].to(p.device))
            if f"opt{i}.exp_avg" in t:
                opt.state[p] = {"step": t[f"opt{i}.step"], "exp_avg": t[f"opt{i}.exp_avg"].to(p.device),
                                "exp_avg_sq": t[f"opt{i}.exp_avg_sq"].to(p.device)}
    return int(meta["epoch"]), history, None


# ---------------------------------------------------------------- what a model was fitted to
def transport_key(bake, kind: str) -> str:
    """A hash of what the functions of `kind` depend on, and nothing else: visibility, normals and
    which texels are of that kind (and for glossy, positions and roughness). Albedo and glossy
    tint multiply outside the integral, so a colour change needs no new model."""
    arrays = [bake.texel_index, bake.visibility_bits, bake.normal]
    diffuse = np.any(bake.albedo > 0, axis=1)
    if kind == "diffuse" and not np.all(diffuse):  # which texels are diffuse: the fit sees those only
        arrays.append(diffuse)  # (`fit_source`); an all-diffuse bake keeps the key it always had
    if kind == "glossy":
        arrays += [bake.position, bake.roughness, np.any(bake.glossy_tint > 0, axis=1)]
    # Hashing the 8 MB of visibility takes tens of ms, and an operation asks several times: the key
    # is kept on the bake object, under a hash of the small arrays it also depends on (the masks,
    # roughness), with the traced arrays made read-only so it cannot go stale.
    memo = getattr(bake, "memo", None)
    small = hashlib.sha1(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays[3:])).hexdigest()
    if memo is not None and (kind, small) in memo:
        return memo[(kind, small)]
    h = hashlib.sha256(f"{kind}:{bake.direction_res}:{bake.texture_size}".encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    key = h.hexdigest()[:16]
    if memo is not None:
        bake.freeze()
        memo[(kind, small)] = key
    return key


def source_key(bake, kind: str, camera=None, config: FitConfig | None = None) -> str:
    """The key of a fit: the transport it compresses, the kind, the camera (glossy) and the fit
    settings. An existing model with this key is reused; anything else is fitted again."""
    cfg = asdict(config or FitConfig())
    if kind == "diffuse":  # a glossy setting: diffuse models keep the keys they had before it
        cfg.pop("glossy_core")
    # whether the fit tries the transport base: models trained before it existed keep their keys
    # (on every scene measured the base is not used, and the fit is then the same either way)
    cfg.pop("base", None)
    cam = None if camera is None else [round(float(c), 6) for c in camera]
    text = json.dumps([transport_key(bake, kind), kind, cam if kind == "glossy" else None, cfg], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def stored_source_key(path: str) -> str | None:
    """The source key in a model file's metadata without loading its weights (None: no usable file)."""
    try:
        from safetensors import safe_open

        with safe_open(path, framework="numpy") as f:
            meta = f.metadata() or {}
        return meta.get("source_hash") if meta.get("format") == FORMAT else None
    except Exception:
        return None


# a fit that leaves more than this share of its functions' norm unexplained is reported. At 64^2
# texels and directions (benchmarks/fit_residuals.py; fit residuals only, no light involved),
# before glossy models kept a lobe core: sharp glossy lobes on a curved surface left 0.33 (the
# sphere at roughness 0.2), roughness 0.4 0.006-0.047, diffuse transport 0.033-0.065. A glossy
# model's residual is now counted off its exact core
RESIDUAL_WARNING = 0.15


def fit_warning(info: dict, name: str, kind: str) -> str | None:
    """The warning for a fit that explains its functions poorly, or None."""
    left = info.get("relative_residual")
    if left is None or left <= RESIDUAL_WARNING:
        return None
    return (f"'{name}' {kind}: the neural model leaves {100 * left:.0f}% of the {kind} transport unexplained, "
            "so expect visible error: compare "
            "Method Haar Wavelets at the same Budget, or raise Direction Resolution")


def checkpoint_note(info: dict, name: str, kind: str) -> str | None:
    """What a fit says when it discarded its checkpoint (not finite, or diverging when resumed)
    and trained afresh, or None."""
    why = info.get("checkpoint_discarded")
    if not why:
        return None
    return f"'{name}' {kind}: the training checkpoint was discarded ({why}); the model was trained afresh"


def stored_info(path: str) -> dict:
    """A model file's info (fit residuals, epochs, config) without loading its weights ({} if unreadable)."""
    try:
        from safetensors import safe_open

        with safe_open(path, framework="numpy") as f:
            meta = f.metadata() or {}
        return json.loads(meta.get("info", "{}")) if meta.get("format") == FORMAT else {}
    except Exception:
        return {}


def stored_latent_key(path: str) -> tuple | None:
    """(model hash, source key) in a latent texture's header, or None."""
    try:
        import OpenEXR

        with io.quiet_output(), OpenEXR.File(path, header_only=True) as f:  # the header is only valid while open
            h = f.header()
            return h.get("nbf_model_hash"), h.get("nbf_source_hash")
    except Exception:
        return None


def transport_source(bake, kind: str, camera=None):
    """The rows a model of `kind` compresses: the bake itself (diffuse) or its glossy V rho cos
    rows toward `camera` (glossy, the glossy texels only; `.scatter` puts them back)."""
    if kind == "diffuse":
        return bake
    if kind != "glossy":
        raise InputError(f"unknown model kind {kind!r}: 'diffuse' or 'glossy'")
    if camera is None:
        raise InputError("glossy texels are shaded toward a camera: give its position (--camera X Y Z)")
    from .glossy import GlossyReferenceShader, GlossyTransport

    return GlossyTransport(GlossyReferenceShader(bake, camera))


class DiffuseRows:
    """The diffuse texels of a bake (non-zero albedo), shaped like a bake for `fit`: the texels
    of a mixed object that only reflect glossily take no share of the diffuse model."""

    def __init__(self, bake):
        self.bake = bake
        self.active = np.nonzero(np.any(bake.albedo > 0, axis=1))[0]
        self.direction_res, self.n_texels = bake.direction_res, len(self.active)
        self.albedo = bake.albedo[self.active]

    def transport(self, start: int = 0, stop: int | None = None, dtype=np.float32) -> np.ndarray:
        idx = self.active[start:stop]
        t = np.maximum(self.bake.normal[idx] @ sphere.texel_directions(self.direction_res).T, 0.0, dtype=np.float32)
        t *= np.unpackbits(self.bake.visibility_bits[idx], axis=1, count=self.direction_res ** 2)
        t *= np.float32(1.0 / np.pi)
        return t.astype(dtype, copy=False)


def fit_source(bake, kind: str, camera=None):
    """The rows a model of `kind` is fitted to: `transport_source`'s, the diffuse ones restricted
    to the diffuse texels (every texel is still encoded, a zero albedo shades it black)."""
    if kind == "diffuse" and not np.all(np.any(bake.albedo > 0, axis=1)):
        return DiffuseRows(bake)
    return transport_source(bake, kind, camera)
