"""Per-texel visibility and diffuse transport.

For each covered texel and each direction w of an N x N octahedral map:
    visibility V(w) = 1 if a ray from the texel towards w escapes the scene, else 0,
    transport  T(w) = V(w) max(0, n.w) / pi           (albedo a is kept per texel: T_rgb = a T).
Directions below the shading horizon (n.w <= 0) are not traced: T is 0 there, and V is stored as
0, the surface itself being the occluder. The shaded radiance is a * sum_w L(w) T(w) dOmega.
"""
from __future__ import annotations

import hashlib
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from . import FORMAT_VERSION, io, sphere
from .errors import Cancelled, InputError
from .raster import TexelSamples


# ---------------------------------------------------------------- occlusion backends
class EmbreeOcclusion:
    """Batched occlusion queries through embreex. Its run() releases the GIL, so threads scale."""

    name = "embreex"

    def __init__(self, triangles: np.ndarray):
        import embreex.rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcs.EmbreeScene()
        tris = np.ascontiguousarray(triangles, dtype=np.float32)
        if len(tris):
            TriangleMesh(self._scene, tris)
        self._empty = not len(tris)

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        if self._empty:
            return np.zeros(len(origins), dtype=bool)
        hit = self._scene.run(origins, directions, query="OCCLUDED")
        return hit != -1


class BVHTreeOcclusion:
    """Fallback through mathutils.bvhtree (ships with Blender), one Python call per ray."""

    name = "bvhtree"

    def __init__(self, triangles: np.ndarray):
        from mathutils.bvhtree import BVHTree

        tris = np.asarray(triangles, dtype=np.float64)
        verts = tris.reshape(-1, 3).tolist()
        polys = np.arange(len(verts)).reshape(-1, 3).tolist()
        self._tree = BVHTree.FromPolygons(verts, polys, all_triangles=True) if polys else None

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        if self._tree is None:
            return np.zeros(len(origins), dtype=bool)
        cast = self._tree.ray_cast
        return np.fromiter((cast(o, d)[0] is not None for o, d in zip(origins.tolist(), directions.tolist())),
                           dtype=bool, count=len(origins))


def make_occlusion(triangles: np.ndarray, backend: str = "auto"):
    """'auto' prefers embreex and falls back to BVHTree; the chosen backend has `.name`."""
    if backend in ("auto", "embreex"):
        try:
            return EmbreeOcclusion(triangles)
        except ImportError:
            if backend == "embreex":
                raise InputError("embreex is not installed: install it from the NBF preferences")
    if backend in ("auto", "bvhtree"):
        try:
            return BVHTreeOcclusion(triangles)
        except ImportError:
            raise InputError("no ray tracer: install embreex from the NBF preferences (or run inside Blender)")
    raise InputError(f"unknown occlusion backend {backend!r}")


def ray_offset(points: np.ndarray, triangles: np.ndarray | None = None) -> float:
    """Origin offset along the face normal that scales with the surface being baked.

    1e-4 of the receiver's own diagonal (`points`: its texels' positions, or any points) keeps rays
    off their own face at any scale; the float32 coordinate term keeps it above Embree's precision
    when it sits far from the origin. The scene (`triangles`) only gives a floor for a receiver of
    no extent: scaled by the whole scene, a small object beside a large ground plane would start
    its rays beyond the plane, and light would leak under it.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(pts):
        return 1e-6
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    magnitude = float(np.abs(pts).max())
    scene = 0.0
    if triangles is not None and len(triangles):
        tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
        scene = float(np.linalg.norm(tris.max(axis=0) - tris.min(axis=0)))
    return max(1e-4 * diag, 64.0 * np.finfo(np.float32).eps * magnitude, 1e-7 * scene, 1e-30)


# ---------------------------------------------------------------- the bake
@dataclass
class BakeResult:
    """What the bake produces for one object, and what the bake file stores."""

    object_name: str
    texture_size: int
    direction_res: int
    texel_index: np.ndarray  # (n,) int64
    position: np.ndarray  # (n, 3) float32
    normal: np.ndarray  # (n, 3) float32
    albedo: np.ndarray  # (n, 3) float32, linear
    visibility_bits: np.ndarray  # (n, N*N/8) uint8, np.packbits of V over directions
    content_hash: str = ""
    stats: dict = field(default_factory=dict)
    glossy_tint: np.ndarray | None = None  # (n, 3) float32: Glossy BSDF colour, 0 on diffuse texels
    roughness: np.ndarray | None = None  # (n,) float32
    visibility_hash: str = ""  # what the traced rays depend on (geometry, occluders, resolutions), not materials
    # what the sun's shadow rays are traced from and against at shade time (sun.SunTrace): the
    # occluders as baked (T, 3, 3), the receiver's triangles (R, 3, 3) and their UVs (R, 3, 2),
    # each texel's triangle, and the ray offset; None in a bake made before they were stored
    occluder_triangles: np.ndarray | None = None
    receiver_positions: np.ndarray | None = None
    receiver_uv: np.ndarray | None = None
    texel_triangle: np.ndarray | None = None
    ray_offset: float = 0.0

    def __post_init__(self):
        if self.glossy_tint is None:
            self.glossy_tint = np.zeros((len(self.texel_index), 3), np.float32)
        if self.roughness is None:
            self.roughness = np.zeros(len(self.texel_index), np.float32)
        self.memo = {}  # keys and arrays computed from this bake's traced arrays (neural.transport_key,
        # the glossy sun core's transposed bits); never saved

    def freeze(self) -> None:
        """Make the traced arrays read-only, so what `memo` holds can never go stale."""
        for a in (self.texel_index, self.visibility_bits, self.normal, self.position):
            if isinstance(a, np.ndarray):
                a.flags.writeable = False

    @property
    def n_texels(self) -> int:
        return len(self.texel_index)

    @property
    def can_trace_sun(self) -> bool:
        """Whether the bake holds what sun.SunTrace traces from and against."""
        return all(a is not None for a in (self.occluder_triangles, self.receiver_positions, self.receiver_uv,
                                           self.texel_triangle))

    @property
    def has_glossy(self) -> bool:
        return bool(np.any(self.glossy_tint > 0))

    @property
    def has_diffuse(self) -> bool:
        return bool(np.any(self.albedo > 0))

    def visibility(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(m, N*N) uint8 visibility of texels start:stop."""
        n_dir = self.direction_res ** 2
        return np.unpackbits(self.visibility_bits[start:stop], axis=1, count=n_dir)

    def transport(self, start: int = 0, stop: int | None = None, dtype=np.float32) -> np.ndarray:
        """(m, N*N) diffuse transport V max(0, n.w) / pi, without albedo."""
        dirs = sphere.texel_directions(self.direction_res)
        cos = self.normal[start:stop] @ dirs.T
        t = np.maximum(cos, 0.0, dtype=np.float32)
        t *= self.visibility(start, stop)
        t *= np.float32(1.0 / np.pi)
        return t.astype(dtype, copy=False)

    # -- file format: .npz written atomically, read with allow_pickle=False
    def save(self, path: str) -> None:
        meta = np.array([FORMAT_VERSION, self.texture_size, self.direction_res], dtype=np.int64)
        io.atomic_savez(path, meta=meta, texel_index=self.texel_index.astype(np.int64),
                        position=self.position, normal=self.normal, albedo=self.albedo,
                        visibility_bits=self.visibility_bits, glossy_tint=self.glossy_tint, roughness=self.roughness,
                        object_name=np.array(self.object_name), content_hash=np.array(self.content_hash),
                        visibility_hash=np.array(self.visibility_hash),
                        **({"occluder_triangles": self.occluder_triangles, "receiver_positions": self.receiver_positions,
                            "receiver_uv": self.receiver_uv, "texel_triangle": self.texel_triangle,
                            "ray_offset": np.array(self.ray_offset, np.float64)} if self.can_trace_sun else {}))

    @classmethod
    def load(cls, path: str) -> "BakeResult":
        if not os.path.isfile(path):
            raise InputError(f"no bake at {path}: run Bake Transport first")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = z["meta"]
                if int(meta[0]) != FORMAT_VERSION:
                    raise InputError(f"{os.path.basename(path)} is bake format {int(meta[0])}, this NBF reads "
                                     f"{FORMAT_VERSION}: bake again")
                return cls(object_name=str(z["object_name"]), texture_size=int(meta[1]),
                           direction_res=int(meta[2]), texel_index=z["texel_index"], position=z["position"],
                           normal=z["normal"], albedo=z["albedo"], visibility_bits=z["visibility_bits"],
                           content_hash=str(z["content_hash"]),
                           glossy_tint=z["glossy_tint"] if "glossy_tint" in z.files else None,
                           roughness=z["roughness"] if "roughness" in z.files else None,
                           visibility_hash=str(z["visibility_hash"]) if "visibility_hash" in z.files else "",
                           **({k: z[k] for k in ("occluder_triangles", "receiver_positions", "receiver_uv",
                                                 "texel_triangle")} | {"ray_offset": float(z["ray_offset"])}
                              if "texel_triangle" in z.files else {}))
        except InputError:
            raise
        except Exception as e:
            raise InputError(f"cannot read bake {os.path.basename(path)} ({e}): bake again") from e


def stored_hash(path: str) -> str | None:
    """The content hash inside a bake file, reading only that entry; None when unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["content_hash"])
    except Exception:
        return None


class BakeJob:
    """A visibility bake in bounded chunks, so a modal operator can step it and cancel between steps.

    Memory is bounded by `chunk_rays` rays in flight (about 40 bytes each) plus the packed
    visibility bits (N*N/8 bytes a texel): 512^2 texels x 64^2 directions is 128 MiB of bits.
    """

    def __init__(self, samples: TexelSamples, occluder_triangles: np.ndarray, albedo: np.ndarray,
                 direction_res: int, object_name: str = "", backend: str = "auto",
                 threads: int | None = None, chunk_rays: int = 1 << 21, content_hash: str = "",
                 glossy_tint: np.ndarray | None = None, roughness: np.ndarray | None = None,
                 visibility_hash: str = "", receiver: tuple | None = None):
        """receiver: (uv (R, 3, 2), positions (R, 3, 3)), the triangles `samples` were rasterised
        from, kept with the occluders so that the sun's shadow rays can be traced at shade time
        (sun.SunTrace); without it the bake shades the sun through the direction cells."""
        if direction_res < 4 or direction_res % 4:
            raise InputError(f"direction_res must be a multiple of 4 and at least 4, got {direction_res}")
        self.samples = samples
        self.n = direction_res
        self.dirs = sphere.texel_directions(direction_res)
        self.occlusion = make_occlusion(occluder_triangles, backend)
        self.offset = ray_offset(samples.position, occluder_triangles) if len(occluder_triangles) else 1e-6
        self.threads = max(1, threads or os.cpu_count() or 1)
        if self.occlusion.name != "embreex":
            self.threads = 1  # BVHTree calls hold the GIL
            chunk_rays = min(chunk_rays, 1 << 18)  # about 0.5 s a step at its 0.5 M rays/s: Esc stays prompt
        n_tex = len(samples.texel_index)
        # about half the directions of a texel are above its horizon
        self.chunk_texels = max(1, int(chunk_rays // max(1, self.n * self.n // 2)))
        self.bits = np.zeros((n_tex, (self.n * self.n + 7) // 8), dtype=np.uint8)
        self.origins = (samples.position + self.offset * samples.geometric_normal.astype(np.float64)).astype(np.float32)
        self.albedo = np.asarray(albedo, dtype=np.float32)
        self.glossy_tint, self.roughness = glossy_tint, roughness
        self.object_name = object_name
        self.content_hash, self.visibility_hash = content_hash, visibility_hash
        self.occluder_triangles = np.asarray(occluder_triangles, np.float32).reshape(-1, 3, 3)
        self.receiver = receiver
        self.cursor = 0
        self.rays = 0
        self.step_seconds = 0.0
        self.started = time.perf_counter()
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    @property
    def n_texels(self) -> int:
        return len(self.samples.texel_index)

    @property
    def done(self) -> bool:
        return self.cursor >= self.n_texels

    @property
    def progress(self) -> float:
        return 1.0 if not self.n_texels else self.cursor / self.n_texels

    def _bake_range(self, a: int, b: int) -> int:
        """Trace texels a:b and write their bits; returns the rays cast. Threads take disjoint ranges."""
        above = (self.samples.normal[a:b] @ self.dirs.T) > 0.0
        ti, di = np.nonzero(above)
        blocked = self.occlusion.occluded(self.origins[a:b][ti], self.dirs[di])
        above[ti[blocked], di[blocked]] = False
        self.bits[a:b] = np.packbits(above, axis=1)
        return len(ti)

    def step(self) -> float:
        """Trace one chunk of texels; returns the progress in [0, 1]."""
        if self.done:
            return 1.0
        a, b = self.cursor, min(self.n_texels, self.cursor + self.chunk_texels)
        t0 = time.perf_counter()
        if self._pool is None or b - a < 2 * self.threads:
            self.rays += self._bake_range(a, b)
        else:
            # the ray set-up in numpy and the Embree calls both release the GIL, so each thread
            # does the whole pipeline for its own slice of texels
            edges = np.linspace(a, b, self.threads + 1).astype(int)
            futures = [self._pool.submit(self._bake_range, lo, hi) for lo, hi in zip(edges[:-1], edges[1:])]
            self.rays += sum(f.result() for f in futures)
        self.step_seconds += time.perf_counter() - t0
        self.cursor = b
        return self.progress

    def run(self, progress=None, cancelled=None) -> "BakeResult":
        """Blocking bake. progress(fraction) is called after each chunk; cancelled() -> True stops it."""
        while not self.done:
            if cancelled is not None and cancelled():
                self.close()
                raise Cancelled("bake cancelled; earlier results are intact")
            f = self.step()
            if progress is not None:
                progress(f)
        return self.result()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def result(self) -> BakeResult:
        self.close()
        s = self.samples
        seconds = time.perf_counter() - self.started
        return BakeResult(
            object_name=self.object_name, texture_size=s.size, direction_res=self.n,
            texel_index=s.texel_index, position=s.position.astype(np.float32), normal=s.normal,
            albedo=self.albedo, visibility_bits=self.bits, content_hash=self.content_hash,
            glossy_tint=self.glossy_tint, roughness=self.roughness, visibility_hash=self.visibility_hash,
            **({} if self.receiver is None else {
                "occluder_triangles": self.occluder_triangles,
                "receiver_uv": np.asarray(self.receiver[0], np.float32).reshape(-1, 3, 2),
                "receiver_positions": np.asarray(self.receiver[1], np.float32).reshape(-1, 3, 3),
                "texel_triangle": np.asarray(s.triangle, np.int32), "ray_offset": float(self.offset)}),
            stats={"backend": self.occlusion.name, "threads": self.threads, "rays": self.rays,
                   "covered_texels": self.n_texels, "skipped_faces": s.skipped_faces,
                   "uncovered_texels": s.size * s.size - self.n_texels, "seconds": seconds,
                   "step_seconds": self.step_seconds, "ray_offset": self.offset},
        )


def content_hash(*arrays, **settings) -> str:
    """A hash of geometry, materials and settings, to tell a stale bake from a current one."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    h.update(repr(sorted(settings.items())).encode())
    return h.hexdigest()[:16]
