"""Shading: the exact discrete reference integral, and writing the result as a texture.

REFERENCE radiance of texel x: a(x) * sum_w T(x, w) L(w) dOmega, one matrix product (T @ L dOmega).
"""
from __future__ import annotations

import numpy as np

from . import linalg, sphere
from .bake import BakeResult
from .errors import InputError


class ReferenceShader:
    """Holds the transport matrix of a bake so a relight is a single (n, N^2) x (N^2, 3) product.

    Above `max_entries` matrix entries the matrix is rebuilt from the visibility bits in chunks on
    every relight instead of being held (bounded memory, slower).
    """

    def __init__(self, bake: BakeResult, max_entries: int = 1 << 26):
        self.bake = bake
        self.n = bake.direction_res
        self.matrix = bake.transport() if bake.n_texels * self.n ** 2 <= max_entries else None
        self.chunk = max(1, max_entries // (4 * self.n ** 2))

    def shade(self, light: np.ndarray) -> np.ndarray:
        """light: (N*N, 3) octahedral radiance -> (n_texels, 3) float32 outgoing radiance."""
        light = np.asarray(light, dtype=np.float32)
        if light.shape != (self.n * self.n, 3):
            raise InputError(f"light map has shape {light.shape}, the bake needs ({self.n * self.n}, 3): "
                             f"resample the environment at direction_res {self.n}")
        weighted = light * np.float32(sphere.texel_solid_angle(self.n))
        if self.matrix is not None:
            irradiance = linalg.tall_skinny(self.matrix, weighted)
        else:
            irradiance = np.empty((self.bake.n_texels, 3), dtype=np.float32)
            for a in range(0, self.bake.n_texels, self.chunk):
                b = min(self.bake.n_texels, a + self.chunk)
                irradiance[a:b] = linalg.tall_skinny(self.bake.transport(a, b), weighted)
        return self.bake.albedo * irradiance


def to_texture(bake: BakeResult, radiance: np.ndarray, margin: int = 2) -> np.ndarray:
    """(S, S, 4) float32 RGBA, bpy row order (row 0 at the bottom); alpha 1 on covered texels.

    The RGB of uncovered texels within `margin` texels of a covered one is dilated from their
    covered neighbours (alpha stays 0), so filtered texture lookups show no black UV seams.
    """
    s = bake.texture_size
    img = np.zeros((s * s, 4), dtype=np.float32)
    img[bake.texel_index, :3] = radiance
    img[bake.texel_index, 3] = 1.0
    img = img.reshape(s, s, 4)
    return dilate(img, margin) if margin > 0 else img


def dilate(img: np.ndarray, margin: int) -> np.ndarray:
    """Fill uncovered (alpha 0) texels ring by ring with the mean of their filled 8-neighbours."""
    rgb = img[..., :3].copy()
    filled = img[..., 3] > 0
    h, w = filled.shape
    for _ in range(margin):
        pad_rgb = np.pad(rgb, ((1, 1), (1, 1), (0, 0)))
        pad_f = np.pad(filled, 1).astype(np.float32)
        acc = np.zeros_like(rgb)
        cnt = np.zeros((h, w), np.float32)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if dy == dx == 1:
                    continue
                f = pad_f[dy:dy + h, dx:dx + w]
                acc += pad_rgb[dy:dy + h, dx:dx + w] * f[..., None]
                cnt += f
        ring = ~filled & (cnt > 0)
        if not ring.any():
            break
        rgb[ring] = acc[ring] / cnt[ring][:, None]
        filled = filled | ring
    out = img.copy()
    out[..., :3] = rgb
    return out


def relative_rmse(estimate: np.ndarray, reference: np.ndarray, mask=None) -> float:
    """sqrt(sum |e - r|^2 / sum |r|^2) over the masked texels (all channels)."""
    e = np.asarray(estimate, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if mask is not None:
        e, r = e[mask], r[mask]
    den = float(np.sum(r * r))
    return float(np.sqrt(np.sum((e - r) ** 2) / den)) if den > 0 else float("inf")
