"""UV rasterisation: which surface point each texel centre of a baked texture sees.

Texel (row, col) of an S x S texture has its centre at uv = ((col + 0.5) / S, (row + 0.5) / S),
row 0 at the bottom, the order of bpy image pixels and of Cycles' bake. Flat index row * S + col.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TexelSamples:
    size: int
    texel_index: np.ndarray  # (n,) int64 flat index of each covered texel, ascending
    triangle: np.ndarray  # (n,) int64 triangle that covers it
    barycentric: np.ndarray  # (n, 3) float64
    position: np.ndarray  # (n, 3) float64 world position
    normal: np.ndarray  # (n, 3) float32 unit shading normal (interpolated corner normals)
    geometric_normal: np.ndarray  # (n, 3) float32 unit face normal, on the side of `normal`
    uv: np.ndarray  # (n, 2) float32 texel centre
    skipped_faces: int  # faces with no UV area or no 3D area
    outside_faces: int = 0  # faces reaching outside the 0..1 UV square (UDIM tiles): only the square is baked

    @property
    def covered(self) -> np.ndarray:
        mask = np.zeros(self.size * self.size, dtype=bool)
        mask[self.texel_index] = True
        return mask.reshape(self.size, self.size)


def rasterize(uv, positions, normals, size: int, max_candidates: int = 1 << 22) -> TexelSamples:
    """Rasterise triangles in UV space at texel centres.

    uv: (T, 3, 2); positions: (T, 3, 3) world space; normals: (T, 3, 3) world corner normals.
    Where UV islands overlap, the later triangle wins. Faces with zero UV area cover no texel
    centre; faces with zero 3D area have no normal and are dropped too; both are counted. Faces
    reaching outside the 0..1 square (UDIM tiles) are baked where they lie inside it, and counted.
    """
    uv = np.asarray(uv, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    t = uv.shape[0]
    p = uv * size - 0.5  # texel-centre coordinates: centre of texel c sits at c
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    area2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    face_n = np.cross(positions[:, 1] - positions[:, 0], positions[:, 2] - positions[:, 0])
    face_len = np.linalg.norm(face_n, axis=1)
    scale = np.max(np.abs(positions)) if t else 1.0
    ok = (np.abs(area2) > 1e-12) & (face_len > 1e-12 * max(scale, 1e-30) ** 2)
    lo = np.clip(np.ceil(p.min(axis=1)), 0, size - 1).astype(np.int64)
    hi = np.clip(np.floor(p.max(axis=1)), 0, size - 1).astype(np.int64)
    w = np.where(ok, hi[:, 0] - lo[:, 0] + 1, 0).clip(min=0)
    h = np.where(ok, hi[:, 1] - lo[:, 1] + 1, 0).clip(min=0)
    inside_bbox = (p.max(axis=1) >= 0).all(axis=1) & (p.min(axis=1) <= size - 1).all(axis=1)
    count = np.where(inside_bbox, w * h, 0)

    best_tri = np.full(size * size, -1, dtype=np.int64)
    best_bary = np.zeros((size * size, 3), dtype=np.float64)
    # group triangles so each group expands to at most max_candidates texel candidates
    csum = np.cumsum(count)
    start = 0
    while start < t:
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + max_candidates, side="right"))
        stop = max(stop, start + 1)
        tris = np.arange(start, stop)
        cnt = count[tris]
        tris = tris[cnt > 0]
        cnt = cnt[cnt > 0]
        start = stop
        if not len(tris):
            continue
        tri = np.repeat(tris, cnt)
        local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        cx = lo[tri, 0] + local % w[tri]
        cy = lo[tri, 1] + local // w[tri]
        # barycentrics of the texel centre (cx, cy)
        dx = cx - p[tri, 0, 0]
        dy = cy - p[tri, 0, 1]
        inv = 1.0 / area2[tri]
        b1 = (dx * e2[tri, 1] - dy * e2[tri, 0]) * inv
        b2 = (e1[tri, 0] * dy - e1[tri, 1] * dx) * inv
        b0 = 1.0 - b1 - b2
        eps = -1e-9
        hit = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
        flat = (cy * size + cx)[hit]
        best_tri[flat] = tri[hit]  # later triangles overwrite earlier ones
        best_bary[flat] = np.stack([b0, b1, b2], axis=1)[hit]

    texel_index = np.nonzero(best_tri >= 0)[0]
    tri = best_tri[texel_index]
    bary = best_bary[texel_index]
    pos = np.einsum("nk,nkc->nc", bary, positions[tri])
    nrm = np.einsum("nk,nkc->nc", bary, normals[tri])
    gn = face_n[tri] / np.maximum(face_len[tri], 1e-300)[:, None]
    nlen = np.linalg.norm(nrm, axis=1)
    nrm = np.where(nlen[:, None] > 1e-8, nrm / np.maximum(nlen, 1e-300)[:, None], gn)
    gn = np.where((np.einsum("nc,nc->n", gn, nrm) < 0)[:, None], -gn, gn)
    col = texel_index % size
    row = texel_index // size
    uvc = np.stack([(col + 0.5) / size, (row + 0.5) / size], axis=1)
    return TexelSamples(
        size=size,
        texel_index=texel_index,
        triangle=tri,
        barycentric=bary,
        position=pos,
        normal=nrm.astype(np.float32),
        geometric_normal=gn.astype(np.float32),
        uv=uvc.astype(np.float32),
        skipped_faces=int((~ok).sum()),
        outside_faces=int((ok & ((uv.min(axis=1) < -1e-6) | (uv.max(axis=1) > 1.0 + 1e-6)).any(axis=1)).sum()),
    )


def erode(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    """Covered texels at least `steps` texels (8-neighbourhood) from any uncovered one."""
    m = mask.copy()
    for _ in range(steps):
        pad = np.pad(m, 1, constant_values=False)
        acc = np.ones_like(m)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                acc &= pad[dy : dy + m.shape[0], dx : dx + m.shape[1]]
        m = acc
    return m


def _mirror(x: np.ndarray, top: np.ndarray) -> np.ndarray:
    """x folded into [0, top] by mirror repeat, as Cycles folds a texel's jittered barycentric
    coordinates back into its triangle (its bake's bake_clamp_mirror_repeat)."""
    top = np.maximum(top, 1e-12)
    k = np.floor(x / top)
    r = x - k * top
    return np.where(k.astype(np.int64) & 1, top - r, r)


def footprint_points(texel_index, size: int, triangle, tri_uv, tri_pos, offsets) -> tuple[np.ndarray, np.ndarray]:
    """(points (m, K, 3) float64, face normal (m, 3) float64, unit): where K sub-samples of each
    texel of an S x S texture lie on its triangle. offsets (K, 2): each sub-sample's offset from the
    texel's centre in texels, in [-1/2, 1/2]. A texel's centre moves by the offset in UV, and its
    barycentric coordinates in the texel's own triangle are folded back into the triangle by mirror
    repeat where the offset leaves it, as Cycles' bake samples a texel (docs/conventions.md,
    *Textures*)."""
    texel_index = np.asarray(texel_index, np.int64)
    tri = np.asarray(triangle, np.int64)
    t_uv = np.asarray(tri_uv, np.float64)[tri]  # (m, 3, 2)
    t_pos = np.asarray(tri_pos, np.float64)[tri]  # (m, 3, 3)
    col, row = texel_index % size, texel_index // size
    centre = np.stack([(col + 0.5) / size, (row + 0.5) / size], axis=1)
    uv = centre[:, None, :] + np.asarray(offsets, np.float64)[None] / size  # (m, K, 2)
    e1, e2 = t_uv[:, 1] - t_uv[:, 0], t_uv[:, 2] - t_uv[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)[:, None]
    d = uv - t_uv[:, None, 0]
    b1 = (d[..., 0] * e2[:, None, 1] - d[..., 1] * e2[:, None, 0]) / det
    b2 = (e1[:, None, 0] * d[..., 1] - e1[:, None, 1] * d[..., 0]) / det
    b1 = _mirror(b1, np.ones_like(b1))
    b2 = _mirror(b2, 1.0 - b1)
    p1, p2 = t_pos[:, 1] - t_pos[:, 0], t_pos[:, 2] - t_pos[:, 0]
    points = t_pos[:, None, 0] + b1[..., None] * p1[:, None] + b2[..., None] * p2[:, None]
    face = np.cross(p1, p2)
    face /= np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
    return points, face
