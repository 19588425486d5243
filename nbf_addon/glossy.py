"""Glossy reflection toward a camera: the triple product of light, visibility and a GGX BRDF slice.

Radiance toward the camera of a texel x with normal n, view direction wo = normalize(camera - x)
(a perspective camera's position; orthographic cameras are not handled yet):
    L_o = tint * sum_w L(w) V(x, w) rho(w, wo) max(0, n.w) dOmega,
    rho = D(h) G2(w, wo) / (4 (n.w) (n.wo)), GGX with alpha = roughness^2, height-correlated Smith G2,
and no Fresnel term (the tint is the reflectance), as Cycles' Glossy BSDF with the GGX distribution.
The bake stays view-independent: the BRDF slice is built at shade time from the camera.
"""
from __future__ import annotations

import numpy as np

from . import sphere
from .bake import BakeResult
from .errors import InputError


def roughness_floor(n: int) -> float:
    """The lowest roughness an n x n direction map resolves: alpha = roughness^2 of about one texel's
    angular width, so the lobe spans a few texels. Below it a lobe falls between texel centres and
    its energy is lost or multiplied (a mirror would shade black)."""
    return float(np.sqrt(np.sqrt(sphere.texel_solid_angle(n))))


def smith_lambda(cos_theta, alpha2):
    c2 = np.clip(cos_theta, 1e-7, 1.0) ** 2
    return 0.5 * (-1.0 + np.sqrt(1.0 + alpha2 * (1.0 - c2) / c2))


def ggx_slice_cos(dirs, normals, views, roughness):
    """rho(w, wo) max(0, n.w) for every direction w (D,3) and texel (normals, views (m,3); roughness (m,))."""
    alpha2 = (np.maximum(np.asarray(roughness, np.float64), 1e-3) ** 4)[:, None]
    cos_i = normals @ dirs.T  # (m, D)
    cos_o = np.einsum("mc,mc->m", normals, views)[:, None]
    h = dirs[None, :, :] + views[:, None, :]
    h /= np.maximum(np.linalg.norm(h, axis=2, keepdims=True), 1e-12)
    cos_h = np.einsum("mdc,mc->md", h, normals)
    d = alpha2 / (np.pi * (cos_h ** 2 * (alpha2 - 1.0) + 1.0) ** 2)
    g2 = 1.0 / (1.0 + smith_lambda(cos_i, alpha2) + smith_lambda(np.broadcast_to(cos_o, cos_i.shape), alpha2))
    rho_cos = d * g2 / (4.0 * np.maximum(cos_o, 1e-6))  # the (n.w) of rho's denominator cancels the cosine
    return np.where((cos_i > 0) & (cos_o > 0), rho_cos, 0.0)


class GlossyReferenceShader:
    """Exact discrete TPI toward a camera for the texels whose glossy tint is non-zero."""

    def __init__(self, bake: BakeResult, camera_position, roughness=None, tint=None, chunk: int = 256,
                 max_entries: int = 1 << 26):
        self.bake = bake
        self.n = bake.direction_res
        self.tint = np.asarray(bake.glossy_tint if tint is None else tint, np.float32)
        # roughness below what the map resolves is shaded at the floor (the bake warns about it)
        self.roughness = np.maximum(np.asarray(bake.roughness if roughness is None else roughness, np.float64),
                                    roughness_floor(self.n))
        self.active = np.nonzero(np.any(self.tint > 0, axis=1))[0]  # diffuse-only texels are skipped
        self.camera_position = tuple(float(c) for c in camera_position)
        views = np.asarray(self.camera_position) - bake.position[self.active].astype(np.float64)
        self.views = views / np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-12)
        self.dirs = sphere.texel_directions(self.n).astype(np.float64)
        self.chunk = chunk
        # for a fixed camera the product V rho cos is a matrix: held when it fits, so a relight is one product
        self.matrix = None
        if len(self.active) * self.n ** 2 <= max_entries:
            self.matrix = np.concatenate([self._rows(a) for a in range(0, len(self.active), chunk)]
                                         or [np.zeros((0, self.n ** 2), np.float32)])

    def _rows(self, a: int) -> np.ndarray:
        idx = self.active[a:a + self.chunk]
        b = ggx_slice_cos(self.dirs, self.bake.normal[idx].astype(np.float64), self.views[a:a + self.chunk],
                          self.roughness[idx])
        vis = np.unpackbits(self.bake.visibility_bits[idx], axis=1, count=self.n * self.n)
        return (vis * b).astype(np.float32)

    def shade(self, light: np.ndarray) -> np.ndarray:
        light = np.asarray(light, np.float64)
        if light.shape != (self.n * self.n, 3):
            raise InputError(f"light map has shape {light.shape}, the bake needs ({self.n * self.n}, 3)")
        out = np.zeros((self.bake.n_texels, 3), np.float32)
        weighted = (light * sphere.texel_solid_angle(self.n)).astype(np.float32)
        if self.matrix is not None:
            out[self.active] = self.matrix @ weighted
        else:
            for a in range(0, len(self.active), self.chunk):
                out[self.active[a:a + self.chunk]] = self._rows(a) @ weighted
        return out * self.tint


class GlossyTransport:
    """The glossy texels' V rho cos rows toward one camera, shaped like a BakeResult for the bases:
    `bases.make_shader(method, GlossyTransport(shader), floats)` compresses glossy transport the
    way the diffuse transport is compressed. Its results cover the glossy texels only; `scatter`
    puts them back in the bake's texel order."""

    def __init__(self, glossy: GlossyReferenceShader):
        self.glossy = glossy
        self.direction_res = glossy.n
        self.n_texels = len(glossy.active)
        self.albedo = glossy.tint[glossy.active]  # the tint plays the albedo's part
        self.has_diffuse = True

    def transport(self, start: int = 0, stop: int | None = None, dtype=np.float32) -> np.ndarray:
        stop = self.n_texels if stop is None else stop
        if self.glossy.matrix is not None:
            return self.glossy.matrix[start:stop].astype(dtype, copy=False)
        rows = [self.glossy._rows(a)[: min(stop, a + self.glossy.chunk) - a]
                for a in range(start, stop, self.glossy.chunk)]
        return np.concatenate(rows).astype(dtype, copy=False) if rows else np.zeros((0, self.direction_res ** 2), dtype)

    def scatter(self, radiance: np.ndarray) -> np.ndarray:
        out = np.zeros((self.glossy.bake.n_texels, 3), np.float32)
        out[self.glossy.active] = radiance
        return out
