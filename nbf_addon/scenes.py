"""The embedded default scene, built in code: a diffuse plane with three occluders.

Used by `make demo`, the benchmarks and the tests, as plain arrays; the bpy tests build the same
meshes in Blender from these arrays, so both paths see identical geometry.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raster import TexelSamples, rasterize


@dataclass
class MeshData:
    name: str
    vertices: np.ndarray  # (V, 3) float64, world space
    triangles: np.ndarray  # (F, 3) int64
    uv: np.ndarray | None = None  # (F, 3, 2) per-corner UVs
    albedo: tuple = (0.8, 0.8, 0.8)
    smooth: bool = False

    @property
    def triangle_positions(self) -> np.ndarray:
        return self.vertices[self.triangles]

    def corner_normals(self) -> np.ndarray:
        """(F, 3, 3): face normals when flat; area-weighted vertex normals when smooth."""
        p = self.triangle_positions
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        if not self.smooth:
            n = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
            return np.repeat(n[:, None, :], 3, axis=1)
        vn = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(vn, self.triangles[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        return vn[self.triangles]

    def rasterize(self, size: int) -> TexelSamples:
        return rasterize(self.uv, self.triangle_positions, self.corner_normals(), size)


def plane(name="Plane", half=2.0, z=0.0) -> MeshData:
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = ((v[f][..., :2] + half) / (2 * half))
    return MeshData(name, v, f, uv)


def box(name, center, size) -> MeshData:
    c, s = np.asarray(center, float), np.asarray(size, float) / 2
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float)
    v = c + corners * s
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    f = np.array([t for a, b, cc, d in quads for t in ((a, b, cc), (a, cc, d))])
    return MeshData(name, v, f, albedo=(0.5, 0.5, 0.5))


def uv_sphere(name, center, radius, segments=24, rings=12) -> MeshData:
    """A smooth UV sphere; its UVs are the (longitude, latitude) square, so it can be baked too."""
    theta = np.linspace(0, np.pi, rings + 1)
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta[1:-1], phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.vstack([[0, 0, 1], ring, [0, 0, -1]]) * radius + np.asarray(center, float)
    f, uv = [], []
    for j in range(segments):
        k = (j + 1) % segments
        u0, u1 = j / segments, (j + 1) / segments  # the seam's last column runs to u = 1
        f.append((0, 1 + j, 1 + k))
        uv.append([(0.5 * (u0 + u1), 1.0), (u0, 1 - 1 / rings), (u1, 1 - 1 / rings)])
        for r in range(rings - 2):
            a, b = 1 + r * segments + j, 1 + r * segments + k
            va, vb = 1 - (r + 1) / rings, 1 - (r + 2) / rings
            f += [(a, a + segments, b + segments), (a, b + segments, b)]
            uv += [[(u0, va), (u0, vb), (u1, vb)], [(u0, va), (u1, vb), (u1, va)]]
        last = 1 + (rings - 2) * segments
        f.append((last + j, len(v) - 1, last + k))
        uv.append([(u0, 1 / rings), (0.5 * (u0 + u1), 0.0), (u1, 1 / rings)])
    return MeshData(name, v, np.array(f), uv=np.array(uv, float), albedo=(0.5, 0.5, 0.5), smooth=True)


def default_scene() -> tuple[list[MeshData], list[MeshData]]:
    """(baked objects, occluders): a 4 x 4 plane with a cube, a sphere and a pillar standing on it."""
    receivers = [plane()]
    occluders = [
        box("Cube", (-0.8, 0.6, 0.4), (0.8, 0.8, 0.8)),
        uv_sphere("Sphere", (0.9, 0.5, 0.5), 0.5),
        box("Pillar", (0.2, -1.0, 0.7), (0.3, 0.3, 1.4)),
    ]
    return receivers, occluders


def sphere_scene() -> tuple[list[MeshData], list[MeshData]]:
    """The default scene with its sphere as the baked object: curved, smooth normals, contact shadow."""
    receivers, occluders = default_scene()
    sphere = next(m for m in occluders if m.name == "Sphere")
    return [sphere], receivers + [m for m in occluders if m is not sphere]


def cluttered_scene(count: int = 400, seed: int = 7) -> tuple[list[MeshData], list[MeshData]]:
    """A harder bake: the plane under `count` random boxes and spheres (most rays hit something)."""
    rng = np.random.default_rng(seed)
    occluders = []
    for i in range(count):
        c = (*rng.uniform(-2.2, 2.2, 2), rng.uniform(0.2, 1.5))
        if i % 2:
            occluders.append(box(f"Box{i}", c, rng.uniform(0.05, 0.35, 3)))
        else:
            occluders.append(uv_sphere(f"Ball{i}", c, rng.uniform(0.03, 0.2), segments=12, rings=6))
    return [plane()], occluders


def all_triangles(meshes) -> np.ndarray:
    return np.concatenate([m.triangle_positions for m in meshes]).astype(np.float32)
