"""The pretrained transport base: NEURAL's decoder trained on procedural receivers, which
`neural.fit` tries as the start of each scene's fit (the paper fine-tunes its base per scene).

A base is a `neural.SceneModel` fitted, exactly as a scene is, to procedural rows
(`datasets.random_receivers`): normals uniform on the sphere, random caps, boxes and tilted
horizons above each surface, and for the glossy base GGX slices over roughness 0.15-1 toward
views in the upper hemisphere. No HDRI enters a transport base (the light side's base is R,
`rotation_base.safetensors`).

    .venv/bin/python -m nbf_addon pretrain-transport --kind diffuse --json --out out/train/transport_base_diffuse.safetensors

(then copied into nbf_addon/data/; the shipped files' commands, times and hashes are in
docs/neural-status.md).

How a scene starts from it (`neural.fit`, `start_from_base`): the scene keeps its own PCA basis
U (the latent is the scene's projection, as without a base). The base's MLP h0 reads its own
latent z0 = U0^T T, which for the scene's rows is close to A z with A = U0^T U (the base's maps
resampled to the scene's directions); so the scene's first sine layer starts as the base's times
A, and the other layers and the K feature maps start as the base's, the maps taken off U. The
base's correction is then scaled by its least-squares gain on the scene's rows (never below 0):
the fit starts no worse than PCA. Where the base lowers the start's loss by less than
MIN_START_DROP, the fit starts at PCA from its own initialisation, as with `FitConfig.base` off.
"""
from __future__ import annotations

import functools
import os

import numpy as np

from . import datasets, sphere

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
BASE_RES = 64  # the base's direction resolution; other resolutions resample its maps
BASE_ROWS = 16384
# a fit starts from the base only where the base lowers its starting loss (the squared residual
# off the scene's PCA) by at least this share. Below it the base's weights would only replace
# SIREN's initialisation, which measured better: started from the base anyway (the gain near 0),
# the four benchmark scenes ended with fit residuals 0.2% to 6% higher (docs/neural-status.md)
MIN_START_DROP = 0.01


def base_path(kind: str) -> str:
    return os.path.join(DATA, f"transport_base_{kind}.safetensors")


class ProceduralRows:
    """Procedural receivers shaped like a bake for `neural.fit`: `transport(a, b)` rows, and for
    glossy rows `core(a, b, k)`, each row's k directions of largest rho cos (as a scene's lobe
    core, found from the BRDF alone; only visibility is data there)."""

    def __init__(self, kind: str, n: int = BASE_RES, count: int = BASE_ROWS, seed: int = 0):
        self.kind, self.direction_res, self.n_texels = kind, n, count
        self.rows, self.lobes = datasets.random_receivers(n, count, np.random.default_rng(seed), kind == "glossy")

    def transport(self, start: int = 0, stop: int | None = None, dtype=np.float32) -> np.ndarray:
        return self.rows[start:stop].astype(dtype, copy=False)

    def core(self, start: int, stop: int, k: int) -> tuple:
        lobe = self.lobes[start:stop]
        part = np.argpartition(-lobe, k - 1, axis=1)[:, :k]
        return np.sort(part, axis=1), None


def pretrain(kind: str, config=None, count: int = BASE_ROWS, seed: int = 0, checkpoint=None, progress=None,
             cancelled=None):
    """Fit the base of `kind` ('diffuse' or 'glossy') at BASE_RES directions: a SceneModel."""
    from . import neural

    config = config or neural.FitConfig(max_rows=count, base=False)
    source = ProceduralRows(kind, BASE_RES, count, seed)
    model = neural.fit(source, kind, config, checkpoint, progress=progress, cancelled=cancelled,
                       source_hash=f"procedural:{kind}:{BASE_RES}:{count}:{seed}")
    model.info["procedural"] = {"rows": count, "seed": seed, "direction_res": BASE_RES}
    model.info["latent_rms"] = latent_rms(source, model)
    return model


def latent_rms(source, model) -> float:
    """The root mean square of a latent entry over `source`'s rows: the scale the base's MLP saw."""
    z = model.latents(source.transport(0, min(source.n_texels, 4096)),
                      source.core(0, min(source.n_texels, 4096), model.core)[0] if model.core else None)
    return float(np.sqrt(np.mean(np.square(z, dtype=np.float64))))


@functools.lru_cache(maxsize=2)
def load(kind: str):
    """The shipped base of `kind`, or None where none is installed."""
    from . import neural

    path = base_path(kind)
    return neural.SceneModel.load(path) if os.path.isfile(path) else None


def resample(maps: np.ndarray, n_from: int, n_to: int, k: int = 4) -> np.ndarray:
    """(n_from^2, c) octahedral maps -> (n_to^2, c), a new array: each target texel the mean of
    k x k sub-texel samples of the nearest source texel (the area mean where n_from is n_to times
    1 to k, the grids nesting)."""
    if n_from == n_to:
        return np.array(maps, np.float32)
    out = np.zeros((n_to * n_to, maps.shape[1]), np.float64)
    for d in sphere.sub_texel_directions(n_to, k):
        out += maps[sphere.direction_to_texel(d, n_from)]
    return (out / (k * k)).astype(np.float32)


def compatible(base, kind: str, hidden: int, layers: int, features: int, w0: float) -> str | None:
    """Why `base` cannot start this fit (None: it can)."""
    if base is None:
        return f"no {kind} transport base is installed ({os.path.basename(base_path(kind))})"
    have = (base.kind, base.layers[0][0].shape[0], len(base.layers) - 1, base.features, base.w0)
    want = (kind, hidden, layers, features, w0)
    if have != want:
        return (f"the base is {have[0]}, {have[1]} wide, {have[2]} sine layers, K = {have[3]}, w0 = {have[4]}; "
                f"this fit asks for {want[0]}, {want[1]} wide, {want[2]} sine layers, K = {want[3]}, w0 = {want[4]}")
    return None


def start_from_base(base, basis: np.ndarray, zscale: np.ndarray, z: np.ndarray, n: int) -> tuple:
    """The base's weights moved into a scene's coordinates: (layers [(W, b)...] with the first
    layer acting on z / zscale, phi (n^2, K) in the scene's function units, before the gain).

    basis: the scene's U (n^2, 192); zscale: its latent scales; z: its rows' latents."""
    n0 = base.direction_res
    u0 = resample(base.basis, n0, n) * np.float32((n0 / n) ** 2)  # so that u0^T T ~ the base's z0
    a = (u0.T @ basis).astype(np.float64)  # z0 ~ A z
    g = float(np.sqrt(np.mean(np.square(z @ a.T)))) / max(float(base.info.get("latent_rms", 1.0)), 1e-30)
    g = g if g > 0 else 1.0  # the scene's functions against the base's, in magnitude
    (w1, b1), rest = base.layers[0], base.layers[1:]
    w1 = (w1.astype(np.float64) / (base.zscale.astype(np.float64) * g)) @ a * zscale.astype(np.float64)
    layers = [(w1.astype(np.float32), b1.copy())] + [(w.copy(), b.copy()) for w, b in rest]
    phi = resample(base.phi, n0, n) * np.float32(g)
    phi -= basis @ (basis.T @ phi)  # the scene's own span is U's
    return layers, phi
