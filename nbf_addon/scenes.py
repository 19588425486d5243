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


def torus(name="Torus", major=1.0, minor=0.35, segments=12, sides=6, z=0.35) -> MeshData:
    """A low-poly, flat-shaded torus lying on z = 0 (its axis vertical), its UVs the (around the
    ring, around the tube) square: under a low sun one side of the ring shadows the other."""
    f, uv, v = [], [], []
    for i in range(segments):
        a = 2 * np.pi * i / segments
        for j in range(sides):
            b = 2 * np.pi * j / sides
            r = major + minor * np.cos(b)
            v.append((r * np.cos(a), r * np.sin(a), z + minor * np.sin(b)))
    for i in range(segments):
        for j in range(sides):
            a, b = i * sides + j, ((i + 1) % segments) * sides + j
            c, d = ((i + 1) % segments) * sides + (j + 1) % sides, i * sides + (j + 1) % sides
            u0, u1, w0, w1 = i / segments, (i + 1) / segments, j / sides, (j + 1) / sides
            f += [(a, b, c), (a, c, d)]
            uv += [[(u0, w0), (u1, w0), (u1, w1)], [(u0, w0), (u1, w1), (u0, w1)]]
    return MeshData(name, np.array(v, float), np.array(f), uv=np.array(uv, float), albedo=(0.8, 0.8, 0.8))


def sun_sky(width: int = 1024, sun_radiance: float = 4000.0, sun_diameter_deg: float = 1.5,
            elevation_deg: float = 35.0, azimuth_deg: float = 30.0) -> np.ndarray:
    """(width / 2, width, 3) float32 equirect: a blue sky over a dark ground, a warm patch low in the
    sky, and a disc sun of `sun_radiance` and the given angular diameter, the order of the real sun
    (0.53 degrees) to a hazy one. Built in code, so no evaluation HDRI is needed to test a sun."""
    h = width // 2
    v = 1.0 - (np.arange(h) + 0.5) / h
    u = (np.arange(width) + 0.5) / width
    uu, vv = np.meshgrid(u, v)
    from .sphere import equirect_to_direction

    d = equirect_to_direction(uu, vv)
    up = np.clip(d[..., 2], 0.0, 1.0)
    sky = np.where(d[..., 2][..., None] > 0, np.array([0.35, 0.55, 1.0]) * (0.4 + 0.6 * up[..., None]),
                   np.array([0.08, 0.07, 0.06]))
    def toward(el, az):
        el, az = np.radians(el), np.radians(az)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    patch = d @ toward(8.0, 200.0) > np.cos(np.radians(12.0))
    sky = np.where(patch[..., None], np.array([3.0, 1.6, 0.6]), sky)
    disc = d @ toward(elevation_deg, azimuth_deg) > np.cos(np.radians(sun_diameter_deg / 2))
    sky = np.where(disc[..., None], sun_radiance, sky)
    return sky.astype(np.float32)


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
