"""Shading: the exact discrete reference integral, and writing the result as a texture.

REFERENCE radiance of texel x: a(x) * sum_w T(x, w) L(w) dOmega, one matrix product (T @ L dOmega).
"""
from __future__ import annotations

import zlib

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
        return linalg.tinted(self.bake.albedo, irradiance)


def to_texture(bake: BakeResult, radiance: np.ndarray, margin: int = 2) -> np.ndarray:
    """(S, S, 4) float32 RGBA, bpy row order (row 0 at the bottom); alpha 1 on covered texels.

    The RGB of uncovered texels within `margin` texels of a covered one is dilated from their
    covered neighbours (alpha stays 0), so filtered texture lookups show no black UV seams.
    """
    s = bake.texture_size
    img = np.zeros((s * s + 1, 4), dtype=np.float32)  # the last row: an always-black neighbour
    img[bake.texel_index, :3] = radiance
    img[bake.texel_index, 3] = 1.0
    for ring, neighbours, count in dilation_rings(bake, margin):
        img[ring, :3] = img[neighbours, :3].sum(axis=1) / count[:, None]
    return img[:-1].reshape(s, s, 4)


def dilation_rings(bake: BakeResult, margin: int) -> list:
    """How the UV borders are dilated, ring by ring: each uncovered texel next to a filled one
    takes the mean of its filled 8-neighbours. It depends only on which texels are covered, so it
    is worked out once per bake and coverage: the sphere's 256^2 texture (60064 texels) is then
    written in 1.8 ms instead of 11.5 ms, more than its relight took. Each ring is (flat texel
    indices (r,), their 8 neighbours' indices (r, 8), with S^2, a black texel, for a neighbour
    that is unfilled or off the texture, and how many are filled (r,))."""
    s = bake.texture_size
    key = ("dilation", margin, s, zlib.crc32(np.ascontiguousarray(bake.texel_index, np.int64).tobytes()))
    if key in bake.memo:
        return bake.memo[key]
    filled = np.zeros(s * s, bool)
    filled[bake.texel_index] = True
    filled = filled.reshape(s, s)
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    rings = []
    for _ in range(margin):
        pad = np.pad(filled, 1)
        count = sum(pad[1 + dy:1 + dy + s, 1 + dx:1 + dx + s].astype(np.int32) for dy, dx in offsets)
        ys, xs = np.nonzero(~filled & (count > 0))
        if len(ys) == 0:
            break
        neighbours = np.full((len(ys), len(offsets)), s * s, np.int64)
        for j, (dy, dx) in enumerate(offsets):
            y, x = ys + dy, xs + dx
            inside = (y >= 0) & (y < s) & (x >= 0) & (x < s)
            use = inside.copy()
            use[inside] = filled[y[inside], x[inside]]
            neighbours[use, j] = y[use] * s + x[use]
        rings.append((ys * s + xs, neighbours, count[ys, xs].astype(np.float32)))
        filled[ys, xs] = True
    bake.memo[key] = rings
    return rings


def relative_rmse(estimate: np.ndarray, reference: np.ndarray, mask=None) -> float:
    """sqrt(sum |e - r|^2 / sum |r|^2) over the masked texels (all channels). A black reference
    (a black environment, a receiver in full shadow) gives 0 where the estimate is black too, and
    inf where it is not."""
    e = np.asarray(estimate, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if mask is not None:
        e, r = e[mask], r[mask]
    den = float(np.sum(r * r))
    num = float(np.sum((e - r) ** 2))
    if den > 0:
        return float(np.sqrt(num / den))
    return 0.0 if num == 0 else float("inf")
