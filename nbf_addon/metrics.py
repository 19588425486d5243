"""Image error metrics of shaded textures: relative RMSE, DSSIM and HDR-FLIP.

Textures are (S, S, 3) linear radiance as written (dilated 2 texels past UV borders, 0 beyond),
the same layout in both images; DSSIM and FLIP are over the whole texture.
"""
from __future__ import annotations

import numpy as np

from .io import tonemap_srgb8
from .shade import relative_rmse  # noqa: F401  (re-exported: one implementation)


def _gaussian_blur(img: np.ndarray, sigma: float = 1.5, radius: int = 5) -> np.ndarray:
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(img, ((radius, radius), (radius, radius), (0, 0)), mode="reflect")
    rows = sum(w * pad[:, i:i + img.shape[1]] for i, w in enumerate(k))
    return sum(w * rows[i:i + img.shape[0]] for i, w in enumerate(k))


def dssim(estimate: np.ndarray, reference: np.ndarray) -> float:
    """(1 - SSIM) / 2 of the two textures tone-mapped alike (the reference's 99th percentile to 1).

    SSIM of Wang et al. 2004: 11x11 Gaussian window (sigma 1.5), C1 = 0.01^2, C2 = 0.03^2, on
    each sRGB channel in [0, 1], averaged.
    """
    ref = np.asarray(reference, np.float64)
    p = np.percentile(ref, 99) if ref.size else 1.0
    exposure = 1.0 / p if p > 0 else 1.0
    a = tonemap_srgb8(estimate, exposure).astype(np.float64) / 255.0
    b = tonemap_srgb8(ref, exposure).astype(np.float64) / 255.0
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mu_a, mu_b = _gaussian_blur(a), _gaussian_blur(b)
    var_a = _gaussian_blur(a * a) - mu_a ** 2
    var_b = _gaussian_blur(b * b) - mu_b ** 2
    cov = _gaussian_blur(a * b) - mu_a * mu_b
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    return float((1.0 - ssim.mean()) / 2.0)


def flip(estimate: np.ndarray, reference: np.ndarray) -> float:
    """Mean HDR-FLIP error (Andersson et al. 2021, NVIDIA's flip-evaluator); nan if it is missing."""
    try:
        import flip_evaluator
    except ImportError:
        return float("nan")
    ref = np.ascontiguousarray(np.clip(reference, 0, None), dtype=np.float32)
    est = np.ascontiguousarray(np.clip(estimate, 0, None), dtype=np.float32)
    if not np.any(ref > 0):
        return float("nan")
    return float(flip_evaluator.evaluate(ref, est, "HDR", applyMagma=False)[1])
