"""Procedural spherical functions for training, on N x N octahedral maps (numpy, float32).

- visibility from random occluders: a tilted horizon plus spherical caps and boxes in direction space;
- diffuse transport V max(0, n.w)/pi for a random normal, and receivers with a normal uniform on
  the sphere and occluders above their surface (diffuse and GGX glossy rows, for the transport base);
- GGX BRDF slices (single scatter, Schlick Fresnel) times the cosine, over the roughness range;
- training-list HDRIs (city, courtyard, forest, interior, studio) under random rotations, crops
  and exposures. The evaluation HDRIs (sunrise, sunset, night) are refused here by name.
"""
from __future__ import annotations

import functools

import numpy as np

from . import envmap, sphere
from .errors import InputError


def random_unit(rng, count, upper=False):
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if upper:
        d[:, 2] = np.abs(d[:, 2])
    return d


def _blocked(dirs: np.ndarray, rng) -> np.ndarray:
    """(m,) bool: the directions `dirs` (m, 3), in a frame whose +z is the surface normal, that a
    tilted horizon and 1-8 caps or boxes block."""
    tilt = random_unit(rng, 1)[0] * rng.uniform(0, 0.4) + np.array([0, 0, 1.0])
    tilt /= np.linalg.norm(tilt)
    blocked = dirs @ tilt < rng.uniform(-0.3, 0.25)
    for _ in range(rng.integers(1, 9)):
        c = random_unit(rng, 1, upper=True)[0]
        if rng.random() < 0.5:
            blocked |= dirs @ c > np.cos(np.radians(rng.uniform(3, 45)))
        else:  # a box in the tangent frame of c
            t, b, _ = frame_of(c).T
            fwd = dirs @ c
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = (dirs @ t) / fwd, (dirs @ b) / fwd
            w, h = rng.uniform(0.05, 0.9, 2)
            blocked |= (fwd > 0) & (np.abs(x) < w) & (np.abs(y) < h)
    return blocked


def random_visibility(n: int, count: int, rng) -> np.ndarray:
    """(count, n*n) float32 in {0, 1}: a tilted horizon and 1-8 caps or boxes."""
    dirs = sphere.texel_directions(n).astype(np.float64)
    out = np.ones((count, n * n), dtype=np.float32)
    for i in range(count):
        out[i, _blocked(dirs, rng)] = 0.0
    return out


def frame_of(nrm: np.ndarray) -> np.ndarray:
    """(3, 3) orthonormal columns (t, b, n) around the unit vector n."""
    t = np.cross(nrm, [0.0, 0.0, 1.0] if abs(nrm[2]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    return np.stack([t, np.cross(nrm, t), nrm], axis=1)


def random_frame(rng) -> np.ndarray:
    """(3, 3) orthonormal columns (t, b, n), n uniform on the sphere."""
    return frame_of(random_unit(rng, 1)[0])


def random_receivers(n: int, count: int, rng, glossy: bool = False) -> tuple:
    """Procedural rows shaped like a bake's, for the transport base (`transport_base.py`): each row
    has a normal uniform on the sphere and random occluders above its surface (`_blocked` in the
    normal's frame).

    Diffuse: (rows V max(0, n.w)/pi, None). Glossy: (rows V rho cos, the rho cos without V), with
    rho a GGX slice (roughness uniform in 0.15-1) toward a view in the upper hemisphere."""
    dirs = sphere.texel_directions(n).astype(np.float64)
    rows = np.empty((count, n * n), np.float32)
    lobes = np.empty((count, n * n), np.float32) if glossy else None
    for i in range(count):
        frame = random_frame(rng)
        local = dirs @ frame
        seen = ~_blocked(local, rng)
        if glossy:
            view = random_unit(rng, 1, upper=True)[0]
            view[2] = max(view[2], 0.05)
            lobes[i] = ggx_slice(n, rng.uniform(0.15, 1.0), frame @ view, frame[:, 2])
            rows[i] = lobes[i] * seen
        else:
            rows[i] = seen * np.maximum(local[:, 2], 0.0) / np.pi
    return rows, lobes


def transport(visibility: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """V max(0, n.w) / pi for each row of visibility and each normal."""
    dirs = sphere.texel_directions(int(round(np.sqrt(visibility.shape[1]))))
    return visibility * np.maximum(normals @ dirs.T, 0.0).astype(np.float32) / np.float32(np.pi)


def ggx_slice(n: int, roughness: float, view, normal=(0.0, 0.0, 1.0), f0: float = 0.04) -> np.ndarray:
    """GGX BRDF slice rho(w, view) max(0, n.w) over the n x n map, (n*n,) float32."""
    w = sphere.texel_directions(n).astype(np.float64)
    nrm = np.asarray(normal, float) / np.linalg.norm(normal)
    v = np.asarray(view, float) / np.linalg.norm(view)
    a2 = max(roughness, 1e-3) ** 4  # alpha = roughness^2, as Blender's Principled BSDF
    cos_i = w @ nrm
    cos_o = float(v @ nrm)
    h = w + v
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    cos_h = h @ nrm
    d = a2 / (np.pi * (cos_h ** 2 * (a2 - 1) + 1) ** 2)

    def smith_g1(c):
        c = np.clip(c, 1e-6, 1.0)
        return 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))

    g = smith_g1(cos_i) * smith_g1(cos_o)
    f = f0 + (1 - f0) * (1 - np.clip(h @ v, 0, 1)) ** 5
    brdf = d * g * f / (4 * np.maximum(cos_i, 1e-6) * max(cos_o, 1e-6))
    return np.where(cos_i > 0, brdf * cos_i, 0.0).astype(np.float32)


def random_ggx(n: int, count: int, rng) -> np.ndarray:
    out = np.empty((count, n * n), dtype=np.float32)
    for i in range(count):
        view = random_unit(rng, 1, upper=True)[0]
        view[2] = max(view[2], 0.05)
        out[i] = ggx_slice(n, rng.uniform(0.15, 1.0), view)
    return out


def training_equirect(name: str) -> np.ndarray:
    """A training HDRI at full resolution; the evaluation HDRIs are refused."""
    if name not in envmap.TRAINING_HDRIS:
        raise InputError(f"{name!r} is not a training HDRI ({', '.join(envmap.TRAINING_HDRIS)}); "
                         "sunrise, sunset and night are for evaluation only")
    return envmap.sanitize(envmap.read_exr(envmap.bundled_hdri(name))).radiance


def box_downsample(img: np.ndarray, factor: int = 4) -> np.ndarray:
    """An equirect map averaged over factor x factor blocks, weighted by each row's solid angle, so
    the integral is kept."""
    h, w = img.shape[0] // factor * factor, img.shape[1] // factor * factor
    lat = np.pi * (0.5 - np.arange(h + 1) / h)
    omega = np.sin(lat[:-1]) - np.sin(lat[1:])
    weighted = img[:h, :w] * omega[:, None, None]
    blocks = weighted.reshape(h // factor, factor, w // factor, factor, -1).sum(axis=(1, 3))
    block_omega = omega.reshape(h // factor, factor).sum(axis=1) * factor
    return (blocks / block_omega[:, None, None]).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _small_equirect(name: str) -> np.ndarray:
    """A training HDRI box-downsampled 4x (energy-preserving), for fast rotated resampling."""
    return box_downsample(training_equirect(name), 4)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def light_map(n: int, name: str, rotation, exposure: float = 1.0, channel: int = 0, crop=None) -> np.ndarray:
    """One colour channel of a training HDRI at `rotation`, (n*n,) float32."""
    img = _small_equirect(name)
    if crop is not None:  # keep a window of longitudes, black elsewhere: a new, partial sky
        img = img.copy()
        w = img.shape[1]
        lo, hi = int(crop[0] * w), int(crop[1] * w)
        mask = np.ones(w, bool)
        mask[lo:hi] = False
        img[:, mask] = 0.0
    light = envmap.equirect_to_octahedral(img, n, rotation, supersample=2)
    return light[:, channel] * np.float32(exposure)


def random_lights(n: int, count: int, rng, names=envmap.TRAINING_HDRIS) -> np.ndarray:
    out = np.empty((count, n * n), dtype=np.float32)
    for i in range(count):
        crop = None
        if rng.random() < 0.25:
            start = rng.uniform(0, 0.7)
            crop = (start, start + rng.uniform(0.2, 0.3))
        out[i] = light_map(n, names[rng.integers(len(names))], random_rotation(rng),
                           exposure=2.0 ** rng.uniform(-3, 3), channel=int(rng.integers(3)), crop=crop)
    return out
