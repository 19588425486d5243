"""The light's latent and the rotation network R: NEURAL's "rotate the encoded map" path.

The light is split once per environment (`split`):
- the **sun**: what the brightest pixels hold above a threshold (4 times the map's mean luminance,
  raised so at most 1% of the pixels take part). It is kept as a list of sub-pixel directions and
  energies, and a rotation turns those directions exactly: a latent of a few hundred floats cannot
  place a 3.5e4 point light to a texel, and a texel off moves every sharp shadow.
- the **sky**: everything else, each pixel at most that threshold. Each colour of it becomes a
  latent z of CENTRES (1536) floats, the weights of a radial basis function network:
  sky(d) = s sum_j k(d.c_j) z_j, with 1536 Fibonacci centres c_j, a Gaussian kernel
  k(t) = exp(kappa (t - 1)), and s the sky's mean kept outside the latent. The light is one map a
  scene, so its latent costs no per-texel storage; 192 centres (the texel latent's size) blur the
  sky to about 15 degrees and 768 to about 7, which glossy lobes see (docs/neural-status.md). The
  encoder is the least-squares fit of z to the octahedral sky at FIT_RES^2 directions or more (a
  fixed linear map per resolution). The decoder works at any direction_res; below FIT_RES a texel
  is the field's mean over it.

**R** takes a latent and a rotation in the continuous 6D form of Zhou et al. 2019 and returns the
rotated latent: z' = P F(Q) z, where F(Q)_ij = f(angle(c_i, Q^T c_j)) is a learned kernel of the
angle between centre i and the rotated centre j (a continuous convolution on the sphere), and P a
learned 1536 x 1536 mixing layer. f is h(angle) (1 + g(angle)), h the Gaussian of twice k's variance
and g a small MLP whose last layer starts at zero, and P starts at the inverse of h(c_i . c_j).
Before training, R is then the least-squares re-projection of the rotated RBF field onto the fixed
centres (K^+ K_Q z, in Gram form: the correlation of two Gaussians is a Gaussian of twice the
variance), and training (`train_rotation.fit`, on the training HDRIs' skies only) starts there.
R is linear in the latent, as a rotation is, and depends on the rotation only through angles:
nothing in it can favour an orientation.

Inference is numpy (the UI process never imports torch): f is tabulated once, so a rotation costs
a lookup of each centre's candidate neighbours (about 30% of the 1536^2 pairs, a third of them
within the cutoff), the decode with P
folded into the decoder (or, for NEURAL's relight, its projection: `RotatedLight.project`) and
the sun's splat, which runs on a helper thread (linalg.helper) beside R's lookup.
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import threading

import numpy as np

from . import envmap, io, linalg, sphere
from .errors import InputError

FORMAT = "nbf-rotation-1"
CENTRES = 1536  # floats a colour in the light latent: 8 x the texel latent (the light is one map a scene)
FIT_RES = 64  # the sky is fitted at max(direction_res, this)^2 directions: more than CENTRES
KERNEL_WIDTH = 0.8  # Gaussian sigma in centre spacings (chosen on the training HDRIs' skies)
CUTOFF = 7.0  # F_ij is zero beyond this many spacings (R's initial kernel there is below 1e-8)
SUN_FACTOR = 4.0  # a pixel brighter than this many times the mean luminance gives its excess to the sun
SUN_MAX_FRACTION = 0.01
# where the sky so split would hold less than this share of the map's light (a point light on a
# dark sky), the threshold is taken again from the sky's own pixels: the mean it is a multiple of
# was the sun's, and each sun pixel would leave the sky a spike its fit rings around (negative
# radiance, shadows 100x too bright). The bundled maps' skies hold 8.7% (studio) to 93%, so their
# split is as it was.
SKY_MIN_SHARE = 0.01
LUMINANCE = envmap.LUMINANCE
BASE_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "rotation_base.safetensors")


@functools.lru_cache(maxsize=1)
def centres() -> np.ndarray:
    """(CENTRES, 3) float64 Fibonacci directions, read-only."""
    i = np.arange(CENTRES) + 0.5
    z = 1.0 - 2.0 * i / CENTRES
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    c = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    c.setflags(write=False)
    return c


@functools.lru_cache(maxsize=1)
def centres32() -> np.ndarray:
    return centres().astype(np.float32)


def spacing() -> float:
    return math.sqrt(4.0 * math.pi / CENTRES)


def kappa() -> float:
    return 1.0 / (KERNEL_WIDTH * spacing()) ** 2


def kernel(cosines) -> np.ndarray:
    return np.exp(kappa() * (np.asarray(cosines, np.float64) - 1.0))


@functools.lru_cache(maxsize=8)
def decoder_matrix(n: int) -> np.ndarray:
    """(n^2, CENTRES) float32: the sky at texel d is s * (K z)_d. Below FIT_RES, K is the mean of
    the field over each texel (over (FIT_RES / n)^2 sub-texels), as a resampled map's texel is the
    mean of the map over it."""
    k = 0.0
    for d in sphere.sub_texel_directions(n, max(1, -(-FIT_RES // n))):
        k = k + kernel(d.astype(np.float64) @ centres().T)
    k = k / max(1, -(-FIT_RES // n)) ** 2
    k[k < 1e-12] = 0.0  # far texels: no float32 denormals (they make the product 10x slower)
    k = k.astype(np.float32)
    k.setflags(write=False)
    return k


@functools.lru_cache(maxsize=8)
def _gram(n: int) -> np.ndarray:
    """K^T K (CENTRES, CENTRES) float64 at n^2 directions, with a 1e-12 ridge (below CENTRES
    texels the fit is underdetermined and the ridge picks the small solution; LightCode fits at
    FIT_RES or finer)."""
    k = decoder_matrix(n).astype(np.float64)
    gram = k.T @ k
    gram[np.diag_indices_from(gram)] += 1e-12 * np.trace(gram) / len(gram)
    gram.setflags(write=False)
    return gram


def encode(sky: np.ndarray, n: int) -> np.ndarray:
    """(n^2, c) octahedral maps -> their (CENTRES, c) least-squares latents, by the normal
    equations (K^T K the first time at each resolution; then a CENTRES^2 solve)."""
    k = decoder_matrix(n).astype(np.float64)
    return np.linalg.solve(_gram(n), k.T @ np.asarray(sky, np.float64))


@functools.lru_cache(maxsize=4)
def encoder_matrix(n: int) -> np.ndarray:
    """(CENTRES, n^2) float64, the encoder as one matrix, (K^T K)^-1 K^T (training uses it)."""
    e = np.linalg.solve(_gram(n), decoder_matrix(n).astype(np.float64).T)
    e.setflags(write=False)
    return e


def product_kernel(cosines) -> np.ndarray:
    """h(t) = exp(kappa / 2 (t - 1)): the integral of k(d.a) k(d.b) over d is nearly a constant
    times h(a.b) (two Gaussians of variance sigma^2 correlate as one of 2 sigma^2)."""
    return np.exp(0.5 * kappa() * (np.asarray(cosines, np.float64) - 1.0))


def gram_inverse() -> np.ndarray:
    """The inverse of h(c_i . c_j), R's mixing layer at the start."""
    return np.linalg.pinv(product_kernel(centres() @ centres().T), rcond=1e-10)


def rotation_6d(matrix) -> np.ndarray:
    """Zhou et al. 2019: the first two columns of the rotation, (6,)."""
    m = np.asarray(matrix, np.float64)
    return np.concatenate([m[:, 0], m[:, 1]])


def matrix_from_6d(six) -> np.ndarray:
    """The rotation of a 6D vector (Gram-Schmidt on its two columns, then their cross product)."""
    a = np.asarray(six, np.float64).reshape(2, 3)
    x = a[0] / np.linalg.norm(a[0])
    y = a[1] - x * (x @ a[1])
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def angles(matrix) -> np.ndarray:
    """(CENTRES, CENTRES) angle between centre i and the rotated centre Q^T c_j, in centre spacings."""
    c = centres()
    cos = c @ (np.asarray(matrix, np.float64).T @ c.T)
    return np.arccos(np.clip(cos, -1.0, 1.0)) / spacing()


TABLE_SIZE = 65537
PAIRS_A_BATCH = 1 << 16  # kernel_product's pairs looked up at a time: 256 KB of cosines, 256 KB of indices


def table_grid() -> tuple[float, float]:
    """(low, per): f's table samples cosines from low = cos(cutoff) to 1, per entries a unit."""
    low = math.cos(CUTOFF * spacing())
    return low, (TABLE_SIZE - 1) / (1.0 - low)


@functools.lru_cache(maxsize=1)
def neighbours() -> tuple[int, np.ndarray, np.ndarray]:
    """The blocks of `RotationModel.kernel_product`: (res, index, candidates). The sphere is cut
    into the res^2 cells of an octahedral map, about 16 centres a cell; index (cells, M) int64
    lists for each cell every centre within the cutoff of any point in it (padded with CENTRES, a
    zero entry), and candidates (cells, 4, M) float32 are those centres' directions times per, with
    the table's offset as a 4th row: (x, 1) against them gives `_lookup`'s table coordinates."""
    res = max(1, round(math.sqrt(CENTRES / 16)))
    k = 16  # each cell's radius: the farthest of a (k + 1)^2 lattice over it, its borders included
    a = np.arange(k + 1) / k
    cols = np.arange(res)
    u = (cols[None, :, None, None] + a[None, None, None, :]) / res + 0 * a[None, None, :, None]
    v = (cols[:, None, None, None] + a[None, None, :, None]) / res + 0 * a[None, None, None, :]
    points = sphere.equal_area_square_to_sphere(u, v).reshape(res * res, -1, 3)
    middle = sphere.texel_directions(res).astype(np.float64)
    radius = np.arccos(np.clip(np.einsum("cpk,ck->cp", points, middle), -1.0, 1.0)).max(axis=1)
    reach = np.minimum(CUTOFF * spacing() + 1.02 * radius + 1e-3, np.pi)  # a margin for the lattice's gaps
    near = (middle @ centres().T) >= np.cos(reach)[:, None]
    index = np.full((res * res, near.sum(axis=1).max()), CENTRES, np.int64)
    for cell, row in enumerate(near):
        found = np.nonzero(row)[0]
        index[cell, :len(found)] = found
    low, per = table_grid()
    padded = np.vstack([centres32() * np.float32(per), np.zeros((1, 3), np.float32)])
    padded = np.hstack([padded, np.full((len(padded), 1), 0.5 - low * per, np.float32)])
    candidates = np.ascontiguousarray(padded[index].transpose(0, 2, 1))  # table coordinates, 4th row the offset
    index.setflags(write=False)
    candidates.setflags(write=False)
    return res, index, candidates


# ---------------------------------------------------------------- the model (numpy inference)
class RotationModel:
    """R's weights: g's layers [(W (out, in), b (out,))...] (SiLU between them) and P (CENTRES, CENTRES)."""

    def __init__(self, layers: list, mixing: np.ndarray, info: dict | None = None):
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.mixing = np.asarray(mixing, np.float64)
        self.info = dict(info or {})
        self._table = None
        self._local = threading.local()  # kernel_product's buffers
        self._mixing32 = None
        self._decoded = {}

    @classmethod
    def initial(cls, hidden: int = 64) -> "RotationModel":
        """R before training: the least-squares re-projection (g = 0, P = the inverse of h(c_i . c_j))."""
        rng = np.random.default_rng(0)
        layers = [(rng.uniform(-1, 1, (hidden, 1)), np.zeros(hidden)),
                  (rng.uniform(-1, 1, (hidden, hidden)) / math.sqrt(hidden), np.zeros(hidden)),
                  (np.zeros((1, hidden)), np.zeros(1))]
        return cls(layers, gram_inverse(), {"trained_steps": 0})

    def g(self, a: np.ndarray) -> np.ndarray:
        x = np.asarray(a, np.float64).reshape(-1, 1)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T.astype(np.float64) + b
            if i < len(self.layers) - 1:
                x = x / (1.0 + np.exp(-x))  # SiLU
        return x[:, 0]

    def f(self, a: np.ndarray) -> np.ndarray:
        """The learned kernel of the angle (in spacings), zero beyond the cutoff."""
        a = np.asarray(a, np.float64)
        out = product_kernel(np.cos(a * spacing())) * (1.0 + self.g(a.ravel()).reshape(a.shape))
        return np.where(a < CUTOFF, out, 0.0)

    def _lookup(self, x: np.ndarray, index: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """f at cosines t given as table coordinates x = per (t - low) + 1/2 (`table_grid`), from a
        table of f over the cosine of the angle: 65537 samples from the cutoff to 1, each cosine
        taking the nearest (within 1.5e-4 of f's peak of 1), 0 beyond the cutoff. No arccos per
        pair. `index` (int32) and `out` (float32, x itself allowed), buffers of x's shape."""
        if self._table is None:
            low, _ = table_grid()
            grid = np.linspace(low, 1.0, TABLE_SIZE)
            table = self.f(np.arccos(np.clip(grid, -1.0, 1.0)) / spacing())
            table[0] = 0.0  # at the cutoff, and every pair beyond it (clipped to this entry)
            self._table = table.astype(np.float32)
        # the cast truncates toward 0, so x >= 0 takes its nearest entry and x in (-1, 0) entry 0;
        # take's clip mode sends the pairs beyond the cutoff (x < 0) to entry 0 and cosines
        # rounded past 1 to the last: two passes fewer than clipping x first
        if index is None:
            index = np.empty(x.shape, np.int32)
        np.copyto(index, x, casting="unsafe")
        return np.take(self._table, index, mode="clip", out=out)

    def _buffers(self, size: int) -> tuple:
        """Two flat buffers (float32, int32) of at least `size` entries for kernel_product, kept a
        thread (the live pass and the settled pass may rotate at once) and reused by every batch of
        every rotation, so none allocates (before the batches, fresh arrays of 2.7 MB cost their
        page faults at every rotation, about 0.4 ms)."""
        held = getattr(self._local, "buffers", None)
        if held is None or len(held[0]) < size:
            held = self._local.buffers = (np.empty(size, np.float32), np.empty(size, np.int32))
        return held

    def kernel_matrix(self, matrix) -> np.ndarray:
        """F(Q), (CENTRES, CENTRES), every pair from f's table (`_lookup`)."""
        c = centres32()
        low, per = table_grid()
        x = c @ ((np.float32(per) * np.asarray(matrix, np.float32).T) @ c.T)  # per c_i . Q^T c_j
        x += np.float32(0.5 - low * per)
        return self._lookup(x)

    @staticmethod
    def blocks(latent: np.ndarray) -> np.ndarray:
        """A latent (CENTRES, c) as `kernel_product` reads it: (cells, M, c) float32, each cell's
        candidate centres' entries (0 for the padding)."""
        index = neighbours()[1]
        z = np.asarray(latent, np.float32)
        return np.ascontiguousarray(np.vstack([z, np.zeros((1, z.shape[1]), np.float32)])[index])

    def kernel_product(self, matrix, blocks: np.ndarray) -> np.ndarray:
        """F(Q) z (CENTRES, c) for z given as `blocks`, equal to kernel_matrix(Q) @ z but over the
        pairs within the cutoff only: (F(Q) z)_i = sum_j f(Q c_i . c_j) z_j, and the rotated
        centres Q c_i are grouped by the cell of `neighbours` they fall in, each group against its
        cell's candidates in one batched product: about 30% of the pairs instead of all."""
        res, _, candidates = neighbours()
        x = centres32() @ np.asarray(matrix, np.float32).T  # rows Q c_i
        cell = sphere.direction_to_texel(x, res)
        order = np.argsort(cell, kind="stable")
        counts = np.bincount(cell, minlength=res * res)
        ordered = cell[order]
        slot = np.arange(len(x)) - (np.cumsum(counts) - counts)[ordered]
        # an empty slot, (0, 0, 0, 1), meets every candidate beyond the cutoff: its outputs are 0
        grouped = np.zeros((res * res, counts.max(), 4), np.float32)
        grouped[:, :, 3] = 1.0  # the 4th coordinate 1 adds the table's offset
        grouped[ordered, slot, :3] = x[order]
        # a few cells at a time, so that a batch's pairs (in buffers reused across batches) stay in
        # cache with the table while they are looked up and summed
        step = max(1, PAIRS_A_BATCH // (grouped.shape[1] * candidates.shape[2]))
        out = np.empty((len(grouped), grouped.shape[1], blocks.shape[2]), np.float32)
        for a in range(0, len(grouped), step):
            b = min(len(grouped), a + step)
            shape = (b - a, grouped.shape[1], candidates.shape[2])
            size = math.prod(shape)
            floats, ints = self._buffers(size)
            pairs = np.matmul(grouped[a:b], candidates[a:b], out=floats[:size].reshape(shape))
            np.matmul(self._lookup(pairs, ints[:size].reshape(shape), out=pairs), blocks[a:b], out=out[a:b])
        fz = np.empty((len(x), blocks.shape[2]), np.float32)
        fz[order] = out[ordered, slot]
        return fz

    def rotate(self, latent: np.ndarray, six) -> np.ndarray:
        """R: (CENTRES, c) latents and a 6D rotation -> the rotated latents (CENTRES, c)."""
        q = matrix_from_6d(six)
        if self._mixing32 is None:
            self._mixing32 = np.ascontiguousarray(self.mixing, np.float32)
        return self._mixing32 @ self.kernel_product(q, self.blocks(latent))

    def decoded_mixing(self, n: int) -> np.ndarray:
        """The decoder times P, (n^2, CENTRES) float32: a rotated latent's sky is K P (F(Q) z), one
        product instead of two (`LightCode.light`)."""
        if n not in self._decoded:
            m = decoder_matrix(n).astype(np.float64) @ self.mixing
            m[np.abs(m) < 1e-12 * np.abs(m).max()] = 0.0  # no float32 denormals (see decoder_matrix)
            self._decoded[n] = np.ascontiguousarray(m, np.float32)
        return self._decoded[n]

    @property
    def hash(self) -> str:
        h = hashlib.sha256(f"{FORMAT}:{CENTRES}:{KERNEL_WIDTH}:{CUTOFF}".encode())
        for a in [self.mixing.astype(np.float32)] + [x for wb in self.layers for x in wb]:
            h.update(np.ascontiguousarray(a, np.float32).tobytes())
        return h.hexdigest()[:16]

    def save(self, path: str) -> None:
        from safetensors.numpy import save_file

        tensors = {"mixing": np.ascontiguousarray(self.mixing, np.float32)}
        for i, (w, b) in enumerate(self.layers):
            tensors[f"g{i}.weight"], tensors[f"g{i}.bias"] = np.ascontiguousarray(w), np.ascontiguousarray(b)
        meta = {"format": FORMAT, "centres": str(CENTRES), "kernel_width": repr(KERNEL_WIDTH),
                "cutoff": repr(CUTOFF), "layers": str(len(self.layers)), "model_hash": self.hash,
                "info": json.dumps(self.info)}
        with io.atomic_path(path) as tmp:
            save_file(tensors, tmp, metadata=meta)

    @classmethod
    def load(cls, path: str = BASE_PATH) -> "RotationModel":
        remedy = "train it again with python -m nbf_addon pretrain-rotation (or reinstall the extension)"
        if not os.path.isfile(path):
            raise InputError(f"no rotation network at {path}: reinstall the extension, or train one with "
                             "python -m nbf_addon pretrain-rotation")

        def build(meta, t):
            if meta.get("format") != FORMAT or int(meta.get("centres", 0)) != CENTRES \
                    or float(meta.get("kernel_width", 0)) != KERNEL_WIDTH or float(meta.get("cutoff", 0)) != CUTOFF:
                raise InputError(f"{os.path.basename(path)} is not a rotation network of this version (format "
                                 f"{meta.get('format')!r}, {meta.get('centres', '?')} centres; this version reads "
                                 f"{FORMAT!r} with {CENTRES}): {remedy}")
            layers = [(t[f"g{i}.weight"], t[f"g{i}.bias"]) for i in range(int(meta["layers"]))]
            return cls(layers, t["mixing"], json.loads(meta.get("info", "{}")))

        return io.load_model_file(path, "rotation network", build, remedy)


@functools.lru_cache(maxsize=1)
def base_model() -> RotationModel:
    """The shipped, pretrained R (nbf_addon/data/rotation_base.safetensors)."""
    return RotationModel.load(BASE_PATH)


# ---------------------------------------------------------------- the light: sun and sky
def split(equirect) -> tuple[np.ndarray, np.ndarray]:
    """(sky, sun) equirect maps with sky + sun = the map; every sky pixel's luminance is at most
    the threshold, and the sun holds the excess of the pixels above it."""
    a = np.asarray(equirect, np.float32)[..., :3]
    h, w = a.shape[:2]
    lum = a @ LUMINANCE
    omega = envmap.row_solid_angles(h, w)
    weight = np.broadcast_to(omega[:, None], lum.shape)
    tau = SUN_FACTOR * float((lum * weight).sum() / weight.sum())
    count = int(SUN_MAX_FRACTION * h * w)

    def capped(tau):  # no more than `count` pixels above the threshold
        if count and (lum > tau).sum() > count:
            return float(np.partition(lum.ravel(), h * w - count)[h * w - count])
        return tau

    tau = capped(tau)
    total = float((lum * weight).sum())
    if tau > 0 and float((np.minimum(lum, tau) * weight).sum()) < SKY_MIN_SHARE * total:
        rest = lum <= tau
        if rest.any() and not (lum[rest] > 0).any():
            # the rest is black (a lamp on a black world): the light is all the sun's, none a sky
            # fit's (which rings negative around a single pixel)
            return np.zeros_like(a), a.copy()
        if rest.any():
            tau = capped(SUN_FACTOR * float((lum * weight)[rest].sum() / weight[rest].sum()))
    if not tau > 0:
        return a.copy(), np.zeros_like(a)
    scale = np.minimum(1.0, tau / np.maximum(lum, np.float32(1e-30)))[..., None].astype(np.float32)
    sky = a * scale
    return sky, a - sky


class LightCode:
    """An environment's light latent, rotated by R: `light(rotation_matrix)` is the (n^2, 3)
    octahedral map, like envmap.FastRotation.light and envmap.equirect_to_octahedral."""

    def __init__(self, equirect, n: int, model: RotationModel | None = None):
        self.n = n
        self.model = model or base_model()
        sky, sun = split(equirect)
        fit = max(n, FIT_RES)  # at 32^2 directions, 1024 texels would not determine 1536 weights
        oct_sky = envmap.equirect_to_octahedral(sky, fit).astype(np.float64)
        self.scale = np.maximum(oct_sky.mean(axis=0), 1e-30)  # (3,), kept outside the latent
        self.latent = encode(oct_sky / self.scale, fit)  # (CENTRES, 3)
        self._blocks = self.model.blocks(self.latent * self.scale)  # scaled: K P F(Q) (s z) is the sky
        # the sun's sub-pixels: those equirect_to_octahedral resamples it with (its default
        # supersampling and the same jittered positions), so the sun splats as the resample does
        h, w = sun.shape[:2]
        sr, sc = envmap.default_supersample(h, n, w)
        omega = envmap.row_solid_angles(h * sr, w * sc)
        lit = (sun @ LUMINANCE) > 0
        dirs, energy = [np.zeros((0, 3))], [np.zeros((0, 3))]
        for r0, r1, uu, vv in envmap.jittered_subpixels(h, w, (sr, sc)) if lit.any() else ():
            rows = np.arange(r0, r1) // sr
            ri, ci = np.nonzero(lit[rows][:, np.arange(w * sc) // sc])
            dirs.append(sphere.equirect_to_direction(uu[ri, ci], vv[ri, ci]))
            energy.append(sun[rows[ri], ci // sc].astype(np.float64) * omega[r0 + ri][:, None])
        self.sun_dirs = np.concatenate(dirs).astype(np.float64)
        energy = np.concatenate(energy)
        self.sun_energy = energy / sphere.texel_solid_angle(n)  # radiance over one texel
        self._sun_rows = np.ascontiguousarray(self.sun_energy.T)  # a colour's weights contiguous for bincount

    def light(self, rotation_matrix) -> np.ndarray:
        """The (n^2, 3) octahedral map under the rotation, float32, the caller's own."""
        return np.array(self.rotated(rotation_matrix))

    def rotated(self, rotation_matrix) -> "RotatedLight":
        """The light under the rotation, kept as R's output F(Q) z and the sun's map until asked
        for: np.asarray gives the map, and `RotatedLight.project` its projection on a basis
        without decoding the sky (NEURAL's relight needs only that)."""
        r = sphere.nearest_rotation(rotation_matrix)
        # the sun's splat runs beside R's kernel product, which releases the GIL in its take and
        # its products: on two cores most of the splat is hidden (0.3-0.5 ms of it on city's 20964
        # sub-pixels at 32^2, against splatting after R)
        pending = linalg.beside(self._sun_map, r) if len(self.sun_dirs) else None
        fz = self.model.kernel_product(matrix_from_6d(rotation_6d(r)), self._blocks)
        if pending is not None:
            sun = pending.result()
        else:
            sun = self._sun_map(r) if len(self.sun_dirs) else np.zeros((self.n * self.n, 3), np.float32)
        return RotatedLight(self, fz, sun)

    def _sun_map(self, r: np.ndarray) -> np.ndarray:
        """The sun's sub-pixels splatted under the rotation r, (n^2, 3) float32: texel d receives
        the map's light at q = R d, so the sun at map direction q lands at R^T q."""
        target = sphere.direction_to_texel(self.sun_dirs @ r, self.n)
        return np.stack([np.bincount(target, weights=w, minlength=self.n * self.n) for w in self._sun_rows],
                        axis=1).astype(np.float32)

    def projected_mixing(self, basis_t: np.ndarray) -> np.ndarray:
        """basis_t (k, n^2) times K P, (k, CENTRES) float32 (a product of a few tens of ms at 64^2;
        RotatedLight.project keeps it in its caller's cache)."""
        return np.ascontiguousarray(basis_t.astype(np.float64) @ self.model.decoded_mixing(self.n), np.float32)


def encoded_rotated(equirect, n: int, rotation_matrix) -> np.ndarray:
    """The light R's output is measured against: the rotated map encoded directly into the same
    light latent (its sky resampled under the rotation and fitted with `encode`, then decoded; its
    sun splatted exactly, as LightCode.rotated splats it), (n^2, 3) float32. R's own error is the
    difference between this and LightCode(equirect, n).light(rotation_matrix); what the latent
    cannot hold (its sky's blur) is in both."""
    sky, sun = split(equirect)
    fit = max(n, FIT_RES)
    oct_sky = envmap.equirect_to_octahedral(sky, fit, rotation_matrix).astype(np.float64)
    scale = np.maximum(oct_sky.mean(axis=0), 1e-30)
    decoded = decoder_matrix(n).astype(np.float64) @ (encode(oct_sky / scale, fit) * scale)
    return (decoded + envmap.equirect_to_octahedral(sun, n, rotation_matrix)).astype(np.float32)


class RotatedLight:
    """LightCode.rotated's result. The sky is K P (F(Q) z), with K P one matrix (the decoder and R's
    mixing layer), plus the sun's splat; `project(basis_t)` is basis_t @ that map, computed as
    (basis_t K P) (F(Q) z) + basis_t @ sun, so NEURAL's relight never decodes the sky."""

    def __init__(self, code: LightCode, fz: np.ndarray, sun: np.ndarray):
        self.code, self.fz, self.sun = code, fz, sun
        self.shape = sun.shape
        self._map = None

    def __array__(self, dtype=None, copy=None):
        if self._map is None:
            sky = linalg.tall_skinny(self.code.model.decoded_mixing(self.code.n), self.fz)
            self._map = np.ascontiguousarray(sky + self.sun, np.float32)
            self._map.setflags(write=False)  # shared by every caller: np.array() copies it
        if dtype is not None and np.dtype(dtype) != self._map.dtype:
            return self._map.astype(dtype)
        return self._map.copy() if copy else self._map

    def project(self, basis_t: np.ndarray, cache: dict | None = None, without=None) -> np.ndarray:
        """basis_t (k, n^2) @ the map, (k, 3) float32. `cache`, a dict the caller keeps with its
        basis (NeuralShader does), holds basis_t K P for each rotation model it met; without one
        that product is formed again at every call. without: (texels, radiance) taken out of the
        sun's splat before its projection (NEURAL's sun core, which `neural.brightest` reads off
        that splat), rather than subtracted from the sum after it, where a bright sun's rounding
        would swallow the sky's share."""
        if basis_t.shape[1] != self.shape[0]:
            raise InputError(f"a basis of {basis_t.shape[1]} directions cannot project a light of {self.shape[0]}")
        model = self.code.model
        hit = None if cache is None else cache.get(id(model))
        if hit is None or hit[0] is not model or hit[1] is not basis_t:
            hit = (model, basis_t, self.code.projected_mixing(basis_t))
            if cache is not None:
                cache[id(model)] = hit
        # unthreaded: a BLAS thread left spinning would take the core of the relight's helper thread
        sun = self.sun
        if without is not None:
            sun = np.array(sun, np.float32)
            sun[without[0]] -= without[1]
        return linalg.unthreaded(hit[2], self.fz) + linalg.unthreaded(basis_t, sun)
