"""Spherical conventions: the one source of truth for every mapping in NBF.

Octahedral maps are Clarberg's equal-area octahedral parameterisation (as in pbrt-v4).
An N x N map stores texel (row, col) at flat index ``row * N + col``; its centre is
(u, v) = ((col + 0.5) / N, (row + 0.5) / N) in the unit square. Every texel covers 4*pi/N^2 sr.

Equirectangular maps follow docs/conventions.md: direction d = (x, y, z) -> u = 0.5 - atan2(y, x) / 2pi,
v = 0.5 + asin(z) / pi, with v = 1 at the top. Arrays of equirect images in NBF are (H, W, C) with
row 0 at the top (as OpenEXR stores them); bpy pixel buffers (row 0 at the bottom) are flipped
once, where they are read.

Rotation follows docs/conventions.md: with R = Euler(rotation, 'XYZ').to_matrix(), light arriving from
world direction d is the map's value at q = R d.
"""
from __future__ import annotations

import functools

import numpy as np

FOUR_PI = 4.0 * np.pi


def equal_area_square_to_sphere(u, v):
    """(u, v) in [0,1]^2 -> unit direction. Clarberg 2008; pbrt-v4 EqualAreaSquareToSphere."""
    u = 2.0 * np.asarray(u, dtype=np.float64) - 1.0
    v = 2.0 * np.asarray(v, dtype=np.float64) - 1.0
    up, vp = np.abs(u), np.abs(v)
    signed_distance = 1.0 - (up + vp)
    r = 1.0 - np.abs(signed_distance)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(r == 0.0, 1.0, (vp - up) / np.where(r == 0.0, 1.0, r) + 1.0) * (np.pi / 4.0)
    z = np.copysign(1.0 - r * r, signed_distance)
    cos_phi = np.copysign(np.cos(phi), u)
    sin_phi = np.copysign(np.sin(phi), v)
    s = r * np.sqrt(np.maximum(0.0, 2.0 - r * r))
    return np.stack([cos_phi * s, sin_phi * s, z], axis=-1)


def equal_area_sphere_to_square(d):
    """Unit direction(s) (..., 3) -> (u, v) in [0,1]^2. Clarberg 2008; pbrt-v4 EqualAreaSphereToSquare."""
    d = np.asarray(d, dtype=np.float64)
    x, y, z = np.abs(d[..., 0]), np.abs(d[..., 1]), np.abs(d[..., 2])
    r = np.sqrt(np.maximum(0.0, 1.0 - z))
    a = np.maximum(x, y)
    b = np.minimum(x, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(a == 0.0, 0.0, b / np.where(a == 0.0, 1.0, a))
    phi = np.arctan(b) * (2.0 / np.pi)
    phi = np.where(x < y, 1.0 - phi, phi)
    v = phi * r
    u = r - v
    lower = d[..., 2] < 0.0
    u, v = np.where(lower, 1.0 - v, u), np.where(lower, 1.0 - u, v)
    u = np.copysign(u, d[..., 0])
    v = np.copysign(v, d[..., 1])
    return 0.5 * (u + 1.0), 0.5 * (v + 1.0)


def wrap_equal_area_square(col, row, n):
    """Integer texel coordinates outside [0, n) -> the texel across the octahedral seam.

    pbrt-v4 WrapEqualAreaSquare: stepping off one edge mirrors the square about its centre line.
    Valid for offsets of less than n texels.
    """
    col = np.asarray(col).copy()
    row = np.asarray(row).copy()
    low, high = col < 0, col >= n
    col = np.where(low, -col - 1, np.where(high, 2 * n - 1 - col, col))
    row = np.where(low | high, n - 1 - row, row)
    low, high = row < 0, row >= n
    row = np.where(low, -row - 1, np.where(high, 2 * n - 1 - row, row))
    col = np.where(low | high, n - 1 - col, col)
    return col, row


def direction_to_texel(d, n):
    """Direction(s) -> flat texel index of an n x n octahedral map."""
    u, v = equal_area_sphere_to_square(d)
    col = np.clip((u * n).astype(np.int64), 0, n - 1)
    row = np.clip((v * n).astype(np.int64), 0, n - 1)
    return row * n + col


@functools.lru_cache(maxsize=16)
def texel_directions(n: int) -> np.ndarray:
    """(n*n, 3) float32 unit directions of the texel centres, flat index row * n + col. Read-only."""
    c = (np.arange(n) + 0.5) / n
    u, v = np.meshgrid(c, c)  # u varies along columns, v along rows
    d = equal_area_square_to_sphere(u.ravel(), v.ravel()).astype(np.float32)
    d.setflags(write=False)
    return d


@functools.lru_cache(maxsize=4)
def nearest_texels(n: int, count: int) -> np.ndarray:
    """(n*n, count) int32: for every texel of an n x n map, the `count` texels whose centres are
    nearest to its centre by angle, nearest first (itself first). Read-only."""
    d = texel_directions(n)
    count = min(count, n * n)
    out = np.empty((n * n, count), np.int32)
    for a in range(0, n * n, 1024):  # 1024 rows of cosines at a time: 64 MB at 128^2
        cos = d[a:a + 1024] @ d.T
        part = np.argpartition(-cos, count - 1, axis=1)[:, :count]
        order = np.argsort(-np.take_along_axis(cos, part, axis=1), axis=1, kind="stable")
        out[a:a + 1024] = np.take_along_axis(part, order, axis=1)
    out.setflags(write=False)
    return out


def sub_texel_directions(n: int, k: int) -> list:
    """k^2 arrays (n*n, 3) float64: for each of a k x k grid of sub-texels, its centre's direction
    in every texel of an n x n map (flat index row * n + col). k = 1 gives the texel centres."""
    out = []
    for a in range(k):
        for b in range(k):
            c = (np.arange(n)[None, :] + (b + 0.5) / k) / n
            r = (np.arange(n)[:, None] + (a + 0.5) / k) / n
            out.append(equal_area_square_to_sphere(c + 0 * r, r + 0 * c).reshape(n * n, 3))
    return out


def texel_solid_angle(n: int) -> float:
    """Solid angle of one texel of an n x n equal-area octahedral map: 4 pi / n^2."""
    return FOUR_PI / (n * n)


def euler_xyz_matrix(rotation) -> np.ndarray:
    """3x3 matrix of mathutils.Euler(rotation, 'XYZ').to_matrix(): rotate about X, then Y, then Z."""
    x, y, z = (float(a) for a in rotation)
    if not all(np.isfinite((x, y, z))):  # before cos and sin, which would warn and give NaN
        from .errors import InputError

        raise InputError(f"the rotation must be three finite angles, got {x} {y} {z}")
    cx, sx, cy, sy, cz, sz = np.cos(x), np.sin(x), np.cos(y), np.sin(y), np.cos(z), np.sin(z)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def nearest_rotation(matrix) -> np.ndarray:
    """The rotation closest to a 3x3 matrix (polar decomposition by SVD): a scaled, slightly sheared
    or drifting matrix (accumulated float error, a 6D network output) is used as the rotation it
    approximates. A matrix that is not near any rotation (singular, a reflection, NaN, or far from
    orthonormal beyond a common scale) is refused."""
    from .errors import InputError

    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        what = f"shape {m.shape}" if m.shape != (3, 3) else "NaN or infinite entries"
        raise InputError(f"the rotation must be a finite 3x3 matrix, got one with {what}")
    u, sv, vt = np.linalg.svd(m)
    if sv[-1] <= 1e-9 * max(sv[0], 1e-300) or np.linalg.det(u @ vt) < 0:
        raise InputError("the rotation matrix is singular or a reflection: give a rotation (Euler angles)")
    if sv[0] / sv[-1] > 1.0 + 0.5:
        raise InputError(f"the matrix is far from a rotation (singular values {np.round(sv, 3).tolist()})")
    return u @ vt


def direction_to_equirect(d):
    """Direction(s) -> equirect (u, v), docs/conventions.md: u = 0.5 - atan2(y, x)/2pi, v = 0.5 + asin(z)/pi."""
    d = np.asarray(d, dtype=np.float64)
    u = 0.5 - np.arctan2(d[..., 1], d[..., 0]) / (2.0 * np.pi)
    v = 0.5 + np.arcsin(np.clip(d[..., 2], -1.0, 1.0)) / np.pi
    return np.mod(u, 1.0), v


def equirect_to_direction(u, v):
    """Inverse of direction_to_equirect."""
    phi = (0.5 - np.asarray(u, dtype=np.float64)) * 2.0 * np.pi
    lat = (np.asarray(v, dtype=np.float64) - 0.5) * np.pi
    c = np.cos(lat)
    return np.stack([c * np.cos(phi), c * np.sin(phi), np.sin(lat)], axis=-1)
