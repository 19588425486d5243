"""Glossy reflection toward a camera: the triple product of light, visibility and a GGX BRDF slice.

Radiance toward the camera of a texel x with normal n, view direction wo = normalize(camera - x)
(a perspective camera's position; Blender's orthographic cameras pass a point far back along their
axis, so every texel is seen along it):
    L_o = tint * sum_w L(w) V(x, w) rho(w, wo) max(0, n.w) dOmega,
    rho = D(h) G2(w, wo) / (4 (n.w) (n.wo)), GGX with alpha = roughness^2, height-correlated Smith G2,
and no Fresnel term (the tint is the reflectance), as Cycles' Glossy BSDF with the GGX distribution.
The bake stays view-independent: the BRDF slice is built at shade time from the camera.
"""
from __future__ import annotations

import numpy as np

from . import linalg, sphere
from .bake import BakeResult
from .errors import InputError
from .neural import snapped


# GlossyReferenceShader.rows evaluates GGX only at a chunk's live directions (above some texel's
# horizon) where they are at most this share of all: putting them in place among zeros costs about
# as much as the GGX passes it saves on a few more
LIVE_SHARE = 0.7


def roughness_floor(n: int) -> float:
    """The lowest roughness an n x n direction map resolves: alpha = roughness^2 of about one texel's
    angular width, so the lobe spans a few texels. Below it a lobe falls between texel centres and
    its energy is lost or multiplied (a mirror would shade black)."""
    return float(np.sqrt(np.sqrt(sphere.texel_solid_angle(n))))


def ggx_slice_cos(dirs, normals, views, roughness, horizon: bool = True, out=None, cosines: bool = False,
                  unit_dirs=None):
    """rho(w, wo) max(0, n.w) for every direction w (D,3) and texel (normals, views (m,3); roughness (m,)),
    (m, D) float32, written into `out` when given; with `cosines`, (that, n.w (m, D)). `unit_dirs`,
    the caller's `_unit64(dirs)` when it has them (a shader's chunks share one).

    The half vector is never formed: (n.h)^2 = (n.w + n.wo)^2 / |w + wo|^2 with |w + wo|^2 =
    2 (1 + w.wo) for unit vectors, so the cosines come from matrix products and the rest is
    elementwise on (m, D), in place and in float32. Only 1 + w.wo is formed in
    float64: it cancels when a grazing light faces a grazing view. `horizon=False` leaves the
    directions below the horizon (n.w <= 0) to the caller, which multiplies by a visibility that
    is 0 there already: they then hold small positive values instead of 0."""
    f32 = np.float32
    # unit length in float64 (float32 texel directions are off by up to 6e-8, which 1 + w.wo
    # would amplify where light and view both graze)
    dirs64, views64 = (_unit64(dirs) if unit_dirs is None else unit_dirs), _unit64(views)
    dirs, normals, views = dirs64.astype(f32), np.asarray(normals, f32), views64.astype(f32)
    a2 = np.maximum(np.asarray(roughness, f32), f32(1e-3)) ** 4  # alpha^2, alpha = roughness^2
    cos_o = np.einsum("mc,mc->m", normals, views)
    cos_i = normals @ dirs.T  # (m, D)
    # 1 + w.wo in float64, then stored in float32
    half = np.add(views64 @ dirs64.T, 1.0, out=np.empty(cos_i.shape, f32), casting="same_kind")
    out = _ggx_cos(cos_i, cos_o, half, a2, out)
    if horizon:
        # below the horizon: a product with the mask, which is exact (every value is finite) and
        # about 15 times faster than copyto's `where` over these masks
        np.multiply(out, cos_i > 0, out=out)
    out[cos_o <= 0] = 0.0  # a texel seen from behind
    return (out, cos_i) if cosines else out


def _ggx_cos(cos_i, cos_o, half, a2, out=None, texels_along: int = 0) -> np.ndarray:
    """rho cos from n.w (m, D), n.wo (m,), 1 + w.wo (m, D) and alpha^2 (m,), all float32,
    elementwise and in place: `half` is overwritten, the result goes to `out` (or `half`). The
    horizon and texels seen from behind are the caller's (ggx_slice_cos, the lobe cores).
    texels_along=1: the arrays are (D, m), a few directions over many texels (SunLobes), so that
    numpy's inner loops run along the texels instead of a few directions. There n.w may be
    (D, 1), for texels that share one normal and one roughness (SunLobes on a flat face): their
    Lambda(n.w) is then worked out once a direction instead of once an entry."""
    f32 = np.float32
    shared = texels_along and cos_i.shape[-1] == 1 and half.shape[-1] > 1
    if texels_along:
        cos_o, a2 = cos_o[None, :], a2[None, :]
    else:
        cos_o, a2 = cos_o[:, None], a2[:, None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # (n.h)^2 clamped to 1 (rounding can push it past 1 when w and wo both graze), as
        # x = 2 (n.h)^2 = (n.w + n.wo)^2 / (1 + w.wo)
        # numpy 1.26 runs maximum and minimum against a scalar about 3 times slower than against
        # an array, so the bounds are rows broadcast along the inner axis (the same values)
        row = (1, half.shape[-1])
        np.maximum(half, np.full(row, 1e-30, f32), out=half)  # w = -wo: 0 / tiny, the horizon test zeroes it
        x = np.add(cos_i, cos_o)
        np.multiply(x, x, out=x)
        np.divide(x, half, out=x)
        np.minimum(x, np.full(row, 2.0, f32), out=x)
        # D's denominator squared, (1 + (n.h)^2 (alpha^2 - 1))^2
        x *= (a2 - f32(1.0)) * f32(0.5)
        x += f32(1.0)
        np.multiply(x, x, out=x)
        # G2's 1 + Lambda_i + Lambda_o, times 2, with 2 Lambda(c) + 1 = sqrt(1 - alpha^2 + alpha^2 / c^2)
        lam_o = np.sqrt(f32(1.0) + a2 * (f32(1.0) / np.maximum(cos_o, f32(1e-7)) ** 2 - f32(1.0)))
        if shared:  # one normal and one alpha^2 (the caller's guarantee): Lambda_i a direction
            a2i = a2[:, :1]
            lam_i = np.maximum(cos_i, f32(1e-7))
            np.multiply(lam_i, lam_i, out=lam_i)
            np.divide(a2i, lam_i, out=lam_i)
            lam_i += f32(1.0) - a2i
            np.sqrt(lam_i, out=lam_i)
            lam = np.add(lam_i, lam_o, out=half)  # the half vector's buffer, reused
        else:
            lam = np.maximum(cos_i, np.full(row, 1e-7, f32), out=half)  # the half vector's buffer, reused
            np.multiply(lam, lam, out=lam)
            np.divide(a2, lam, out=lam)
            lam += f32(1.0) - a2
            np.sqrt(lam, out=lam)
            lam += lam_o
        # rho cos = D G2 / (4 n.wo) = alpha^2 / (2 pi den^2 lam n.wo): rho's (n.w) cancels the cosine
        lam *= x
        scale = a2 / (f32(2.0 * np.pi) * np.maximum(cos_o, f32(1e-6)))
        return np.divide(scale, lam, out=lam if out is None else out)


def _along_rows(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """np.take_along_axis(a, index, axis=1) for a 2-D `a`, as one flat take (several times faster
    over 65536 rows: take_along_axis broadcasts an index array a dimension)."""
    a = np.ascontiguousarray(a)
    flat = index + (np.arange(len(a)) * a.shape[1])[:, None]
    return a.reshape(-1).take(flat, mode="clip")


def _largest(values: np.ndarray, size: int, chunk: int = 4096) -> np.ndarray:
    """The columns of each row's `size` largest values, (m, size) intp in descending order of
    value, ties to the lower column; `values` (m, c) float32 >= 0 (-0 counts as 0, NaN as the
    largest). Each row's (value, column) pairs are packed into int64 keys, whose order is theirs,
    and sorted with numpy's vectorised integer sort: over 65536 x 256 lobe candidates, 70 ms against
    argpartition's 220 (benchmarks/products.py --top)."""
    m, c = values.shape
    shift = max(1, int(c - 1).bit_length())
    column = np.arange(c, dtype=np.int64)
    out = np.empty((m, size), np.intp)
    for a in range(0, m, chunk):
        keys = (values[a:a + chunk] + np.float32(0.0)).view(np.int32).astype(np.int64)  # -0 -> +0
        np.subtract(np.int64(0x7FFFFFFF), keys, out=keys)  # the float bits of x >= 0 grow with x
        np.left_shift(keys, shift, out=keys)
        keys |= column
        keys.sort(axis=1)
        out[a:a + chunk] = keys[:, :size] & ((1 << shift) - 1)
    return out


def _unit64(v) -> np.ndarray:
    v = np.asarray(v, np.float64)  # a zero vector (a camera at the texel) stays zero: seen from behind
    return v / np.maximum(np.sqrt(np.einsum("mc,mc->m", v, v)), 1e-300)[:, None]


class GlossyReferenceShader:
    """Exact discrete TPI toward a camera for the texels whose glossy tint is non-zero."""

    def __init__(self, bake: BakeResult, camera_position, roughness=None, tint=None, chunk: int = 64,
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
        # a texel seen from behind (n.wo <= 0, the float32 test of ggx_slice_cos) reflects nothing
        # toward the camera: its row is 0 and is never computed (about half a closed object's texels)
        self.facing = np.einsum("mc,mc->m", np.asarray(bake.normal[self.active], np.float32),
                                self.views.astype(np.float32)) > 0
        self.dirs = sphere.texel_directions(self.n)
        self._dirs64 = _unit64(self.dirs)  # as ggx_slice_cos forms them, once for every chunk
        self.chunk = chunk
        # for a fixed camera the product V rho cos is a matrix: held when it fits, so a relight is one
        # product. Built at the first shade(): a one-pass user (an encode toward a new view) streams
        # the rows instead and never pays for the 4 bytes per entry.
        self.matrix = None
        self._fits = len(self.active) * self.n ** 2 <= max_entries
        self._cores: dict = {}  # core(): per size, every active texel's directions and values

    def rows(self, start: int = 0, stop: int | None = None, core: int = 0) -> np.ndarray:
        """V rho cos of the active texels start..stop, (stop - start, N^2) float32, `chunk` texels at
        a time, so each elementwise pass stays in the core's cache (64 texels: 15% faster than 256
        at 32^2 directions; threads gain nothing on this 2-core machine). A chunk whose texels'
        horizons leave out enough directions (`LIVE_SHARE`: a plane's chunks keep a hemisphere)
        evaluates GGX at the others only; the rows are the same, to float32 rounding (numpy's
        vector loops may round the last bit otherwise over arrays of another shape).

        core: also work out these texels' lobe cores of that size (`core()`) from the same GGX
        values, before the visibility multiplies them, instead of evaluating GGX again."""
        stop = len(self.active) if stop is None else min(stop, len(self.active))
        out = np.empty((max(0, stop - start), self.n ** 2), np.float32)
        size = min(int(core), self.n * self.n)
        pending = np.zeros(0, np.intp)
        if size:  # the facing texels of the range whose cores are not known yet
            done = self._core_cache(size)[2]
            pending = np.nonzero(~done[start:stop] & self.facing[start:stop])[0] + start
        if len(pending):
            candidates = self._candidates(pending, size)
            lobe = np.empty(candidates.shape, np.float32)  # rho cos at the candidates, 0 below the horizon
            slot = np.full(stop - start, -1, np.intp)
            slot[pending - start] = np.arange(len(pending))
        d = self.n ** 2
        # GGX only where the light can reach a texel of the chunk: beyond every texel's horizon V
        # is 0 (the bake traces above it), so those entries are 0 and are not evaluated
        live_sets = self._live(start, stop)
        spread = None  # the flat positions of the last live set's entries in a chunk's rows
        for a in range(start, stop, self.chunk):
            b = min(stop, a + self.chunk)
            block, facing = out[a - start:b - start], self.facing[a:b]
            seen = slice(a, b) if facing.all() else np.nonzero(facing)[0] + a
            idx = self.active[seen]
            normals = self.bake.normal[idx]
            live = np.nonzero(live_sets[(a - start) // self.chunk])[0]
            target = block if facing.all() else np.empty((len(idx), d), np.float32)
            if len(live) > LIVE_SHARE * d:  # too few to skip: putting them in place would cost more
                rows = ggx_slice_cos(self.dirs, normals, self.views[seen], self.roughness[idx], horizon=True,
                                     out=target, unit_dirs=self._dirs64)
            else:  # the live directions, then put in place among zeros
                packed = ggx_slice_cos(self.dirs[live], normals, self.views[seen], self.roughness[idx],
                                       horizon=True, unit_dirs=self._dirs64[live])
                if spread is None or spread[0] != len(idx) or not np.array_equal(spread[1], live):
                    spread = (len(idx), live, (np.arange(len(idx))[:, None] * d + live).ravel())
                target.fill(0.0)
                target.reshape(-1)[spread[2]] = packed.reshape(-1)
                rows = target
            if len(pending):  # rho cos at the candidates, 0 below the horizon, before V multiplies
                at = slot[np.arange(a, b)[facing] - start]
                mine = at >= 0
                if mine.any():
                    flat = candidates[at[mine]] + (np.nonzero(mine)[0] * self.n ** 2)[:, None]
                    lobe[at[mine]] = rows.reshape(-1).take(flat)
            rows *= np.unpackbits(self.bake.visibility_bits[idx], axis=1, count=self.n * self.n)  # 0 below n.w = 0
            if not facing.all():
                block[:] = 0.0
                block[facing] = rows
        if len(pending):
            self._store_core(pending, *self._pick(pending, candidates, lobe, size))
        return out

    def _live(self, start: int, stop: int) -> np.ndarray:
        """(chunks, N^2) bool, for each `chunk` of the active texels start..stop: the directions
        above the horizon of at least one of its texels, from a cone around their mean normal that
        holds them all (a few directions just below every horizon may be kept; they evaluate to
        0); every direction where a chunk's normals spread over a hemisphere."""
        n = np.asarray(self.bake.normal[self.active[start:stop]], np.float64)
        chunks = -(-len(n) // self.chunk)
        pad = np.concatenate([n, np.repeat(n[-1:], chunks * self.chunk - len(n), axis=0)]).reshape(chunks, self.chunk, 3)
        # texels seen from behind have no row: their normals count for nothing (a chunk with none
        # seen gets every direction, and no GGX is evaluated for it)
        seen = np.concatenate([self.facing[start:stop], np.zeros(chunks * self.chunk - len(n), bool)])
        seen = seen.reshape(chunks, self.chunk)
        pad = np.where(seen[:, :, None], pad, 0.0)
        mean = pad.sum(axis=1)
        norm = np.maximum(np.linalg.norm(mean, axis=1), 1e-300)
        mean /= norm[:, None]
        lowest = np.where(seen, np.einsum("ckx,cx->ck", pad, mean), 1.0).min(axis=1)  # the widest seen normal's cos
        # a direction more than 90 degrees plus that angle from the mean is below every horizon
        bound = -np.sqrt(np.maximum(0.0, 1.0 - lowest * lowest)) - 1e-4
        live = (mean @ self._dirs64.T) > bound[:, None]
        live[(lowest <= 0.0) | (norm < 1e-6)] = True
        return live

    def core(self, start: int = 0, stop: int | None = None, size: int = 32) -> tuple:
        """The lobe core of the active texels start..stop: the `size` directions where rho cos is
        largest, and V rho cos there, as ((m, size) intp texel indices, ascending along each row,
        (m, size) float32). A texel seen from behind gets the first `size` directions and 0.

        The directions depend on the geometry and the camera only: they are the largest among the
        8 x size texels nearest to the mirror direction of the view (`sphere.nearest_texels`), so
        only the visibility there is extra data. For a sharp lobe on a curved surface these few
        directions hold most of the function's energy, and no fixed basis of a few hundred maps
        follows them as the lobe turns with the normal (docs/neural-status.md).

        Worked out once a texel and kept (an encode and the shader's terms both read it), here or
        by `rows(..., core=size)`."""
        stop = len(self.active) if stop is None else min(stop, len(self.active))
        size = min(int(size), self.n * self.n)
        core, values, done = self._core_cache(size)
        pending = np.nonzero(~done[start:stop])[0] + start
        for a in range(0, len(pending), 1024):
            at = pending[a:a + 1024]
            at = at[self.facing[at]]  # the others keep the cache's first directions and 0
            if len(at):
                self._store_core(at, *self._core_of(at, size))
        done[pending] = True
        return core[start:stop], values[start:stop]

    def _core_cache(self, size: int) -> tuple:
        """Per core size: (directions (n, size), values (n, size), worked out (n,)) of the active
        texels; a texel seen from behind has the first `size` directions and 0, and is worked out."""
        if size not in self._cores:
            m = len(self.active)
            self._cores[size] = (np.broadcast_to(np.arange(size, dtype=np.intp), (m, size)).copy(),
                                 np.zeros((m, size), np.float32), ~self.facing.copy())
        return self._cores[size]

    def _store_core(self, at: np.ndarray, core: np.ndarray, values: np.ndarray) -> None:
        cache = self._core_cache(core.shape[1])
        cache[0][at], cache[1][at] = core, values
        cache[2][at] = True

    def _candidates(self, at: np.ndarray, size: int, normals=None, views=None) -> np.ndarray:
        """The 8 x size texel directions nearest to the mirror direction of the view, for the active
        texels at positions `at` (their float64 normals and unit views, when the caller has them):
        (len(at), 8 size) int32."""
        normals = np.asarray(self.bake.normal[self.active[at]], np.float64) if normals is None else normals
        views = _unit64(self.views[at]) if views is None else views
        mirror = 2.0 * np.einsum("mc,mc->m", normals, views)[:, None] * normals - views
        return sphere.nearest_texels(self.n, min(self.n * self.n, 8 * size))[sphere.direction_to_texel(mirror, self.n)]

    def _pick(self, at: np.ndarray, candidates: np.ndarray, rho: np.ndarray, size: int) -> tuple:
        """The `size` candidates of largest rho cos, ascending, and V rho cos there."""
        if size < candidates.shape[1]:
            top = _largest(rho, size)
            core, values = _along_rows(candidates, top).astype(np.intp), _along_rows(rho, top)
        else:
            core, values = candidates.astype(np.intp), rho
        # ascending directions: texels with the same set then have the same row (masked_latents and
        # the shader's core terms share work between them), and a relight's gathers run forward
        order = np.argsort(core, axis=1)
        core, values = _along_rows(core, order), _along_rows(values, order)
        bits = self.bake.visibility_bits[self.active[at]]  # np.packbits order: direction j is bit 7 - j % 8 of byte j // 8
        values *= (_along_rows(bits, core >> 3) >> (7 - (core & 7)).astype(np.uint8)) & 1
        return core, values.astype(np.float32)

    def _core_of(self, at: np.ndarray, size: int) -> tuple:
        """The cores of the active texels at positions `at` (all facing the camera), GGX evaluated
        at their candidates as the rows evaluate it."""
        f32 = np.float32
        d = self.n * self.n
        idx = self.active[at]
        normals64, views64 = np.asarray(self.bake.normal[idx], np.float64), _unit64(self.views[at])
        candidates = self._candidates(at, size, normals64, views64)
        # the cosines from two small products over every direction, then read at the candidates:
        # n.w in float32 and 1 + w.wo in float64, as ggx_slice_cos forms them
        dirs64 = _unit64(self.dirs)
        normals = np.asarray(self.bake.normal[idx], f32)
        flat = candidates + (np.arange(len(idx)) * d)[:, None]  # take is faster than take_along_axis
        cos_i = (normals @ dirs64.astype(f32).T).reshape(-1).take(flat, mode="clip")
        half = (1.0 + (views64 @ dirs64.T).reshape(-1).take(flat, mode="clip")).astype(f32)
        a2 = np.maximum(np.asarray(self.roughness[idx], f32), f32(1e-3)) ** 4
        rho = _ggx_cos(cos_i, np.einsum("mc,mc->m", normals, views64.astype(f32)), half, a2)
        rho *= cos_i > 0  # below the horizon (every value is finite: the product is exact)
        return self._pick(at, candidates, rho, size)

    def shade(self, light: np.ndarray) -> np.ndarray:
        light = np.asarray(light, np.float64)
        if light.shape != (self.n * self.n, 3):
            raise InputError(f"light map has shape {light.shape}, the bake needs ({self.n * self.n}, 3)")
        out = np.zeros((self.bake.n_texels, 3), np.float32)
        weighted = (light * sphere.texel_solid_angle(self.n)).astype(np.float32)
        if self.matrix is None and self._fits:
            self.matrix = self.rows()
        if self.matrix is not None:
            out[self.active] = linalg.tall_skinny(self.matrix, weighted)
        else:
            step = max(self.chunk, (1 << 22) // self.n ** 2)  # 16 MiB of rows at a time
            for a in range(0, len(self.active), step):
                out[self.active[a:a + step]] = linalg.tall_skinny(self.rows(a, a + step), weighted)
        return out * self.tint


# SunLobes.radiance's elementwise passes run over this many (direction, texel) entries at a time:
# over 65536 texels x 16 directions on the plane, 5.3 ms on one core and 3.4 ms on two, against
# 6.3 and 4.8 ms at a quarter of it (each array 1 MB, in the 2 MB L2)
SUN_BLOCK = 1 << 18


class SunLobes:
    """A glossy shader's exact V rho cos at a light's brightest directions (its sun), for the
    NEURAL relight's sun core (neural.SunCore is the diffuse one): GGX evaluated at shade time
    from each texel's normal, view and roughness, as the rows evaluate it, times the bake's
    visibility bits there (the rows also test n.w > 0 themselves, where this relies on V being 0
    below the horizon: the same to rounding at grazing angles). Only the bits are data (direction_res^2 / 32 floats a texel, as
    REFERENCE stores). They are read a direction at a time from a transposed copy, which is kept
    in the bake's `memo` for every camera (the active texels are its key): building it takes
    about 45 ms at 256^2 texels and 32^2 directions, and 0.6 s at 64^2."""

    def __init__(self, glossy: GlossyReferenceShader):
        import hashlib

        f32 = np.float32
        bake = glossy.bake
        self.n, self.m = glossy.n, len(glossy.active)
        self._bake, self._active = bake, glossy.active
        self._key = ("sun_planes", hashlib.blake2b(np.ascontiguousarray(glossy.active).tobytes(),
                                                   digest_size=16).digest())
        # only the texels facing the camera are evaluated (texels seen from behind reflect nothing:
        # about half a closed object's); `seen` None when they all face it
        self.seen = None if glossy.facing.all() else np.nonzero(glossy.facing)[0]
        at = slice(None) if self.seen is None else self.seen
        idx = glossy.active[at]
        # float32 normals and unit views as ggx_slice_cos forms them; (3, k), so that a product
        # with a few directions runs along the texels
        normals = np.asarray(bake.normal[idx], f32)
        views64 = _unit64(glossy.views[at])
        self.normals_t = np.ascontiguousarray(normals.T)
        self.views64_t = np.ascontiguousarray(views64.T)
        self.cos_o = np.einsum("mc,mc->m", normals, views64.astype(f32))
        self.a2 = np.maximum(np.asarray(glossy.roughness[idx], f32), f32(1e-3)) ** 4
        # runs of facing texels with one normal and one roughness, numbered: a block within one
        # run (a flat face's) works its n.w and Lambda(n.w) out once a direction (_rho)
        same = (normals[1:] == normals[:-1]).all(axis=1) & (self.a2[1:] == self.a2[:-1])
        self._flat = np.concatenate([[0], np.cumsum(~same)])
        self._dirs64 = glossy._dirs64

    def _planes(self) -> np.ndarray:
        """(N^2, ceil(m / 8)) uint8: direction d's visibility over the active texels, packed."""
        memo = getattr(self._bake, "memo", None)
        planes = None if memo is None else memo.get(self._key)
        if planes is None:
            planes = linalg.transpose_bits(self._bake.visibility_bits[self._active], self.n * self.n)
            if memo is not None:  # one copy a bake: those of other glossy texel sets go
                for key in [k for k in list(memo) if isinstance(k, tuple) and k[:1] == ("sun_planes",)]:
                    memo.pop(key, None)
                self._bake.freeze()  # the bits read-only, so the copy cannot go stale
                memo[self._key] = planes
        return planes

    def radiance(self, dirs: np.ndarray, values: np.ndarray, block: int | None = None,
                 decoded: np.ndarray | None = None, planes: np.ndarray | None = None) -> np.ndarray:
        """(m, 3) sum_j V rho cos(w_j) L_j dOmega over the active texels, for directions `dirs`
        (texel indices) and their light `values` (j, 3). decoded: (j, m) the texels' decoded
        V rho cos there, whose visibility is then the snapped one (neural.snapped: neural's
        SUN_VISIBILITY "DECODED") and the bits are never read. planes: visibility planes read in
        place of the bake's (`snapped_planes`: that snapped visibility at every direction, worked
        out once). The facing texels are taken `block` at a
        time (a multiple of 8: whole bytes of the bits; by default SUN_BLOCK entries over the j
        directions), so that each elementwise pass stays in the core's L2; a block whose bits are
        all 0 is skipped, and the blocks are shared among the cores (linalg.helper), as a large
        DenseRows relight shares its rows."""
        f32 = np.float32
        out = np.zeros((3, self.m), f32)
        k = len(self.cos_o)
        if len(dirs) == 0 or k == 0:
            return out.T
        if block is None:
            block = max(8, SUN_BLOCK // len(dirs) // 8 * 8)
        if block <= 0 or block % 8:
            raise ValueError(f"block {block}: a positive multiple of 8 (whole bytes of the bits)")
        weights_t = np.ascontiguousarray((np.asarray(values, f32) * f32(sphere.texel_solid_angle(self.n))).T)  # (3, j)
        d64 = self._dirs64[dirs]
        if decoded is None:  # the bits at those directions, 0 below the horizon
            visibility = (self._planes() if planes is None else planes)[dirs]
        else:  # or the facing texels' decoded values there
            visibility = np.ascontiguousarray(decoded if self.seen is None else decoded[:, self.seen], f32)
        work = (weights_t, d64, np.ascontiguousarray(d64.astype(f32)), visibility, decoded is not None)
        res = out if self.seen is None else np.zeros((3, k), f32)  # the facing texels' sums
        blocks = -(-k // block)
        parts = max(1, min(linalg.cores(), blocks))
        linalg.shared(self._part, [blocks * i // parts * block for i in range(parts)] + [k], block, work, res)
        if self.seen is not None:
            out[:, self.seen] = res
        return out.T  # a transposed view, as neural._add_rows adds

    def snapped_planes(self, decoded_at, group: int = 64) -> np.ndarray:
        """The snapped visibility (`radiance`'s with decoded values) at every direction, packed
        over the active texels as `_planes` packs the bits (0 for the texels seen from behind):
        decoded_at(dirs) gives the texels' decoded V rho cos there, (j, m), a group of directions
        at a time, and GGX is evaluated there as a relight evaluates it."""
        f32 = np.float32
        planes = np.zeros((self.n * self.n, -(-self.m // 8)), np.uint8)
        k = len(self.cos_o)
        if k == 0:
            return planes
        block = max(8, SUN_BLOCK // group // 8 * 8)
        for g in range(0, self.n * self.n, group):
            dirs = np.arange(g, min(self.n * self.n, g + group))
            decoded = decoded_at(dirs)
            d64 = self._dirs64[dirs]
            d32 = np.ascontiguousarray(d64.astype(f32))
            if self.seen is not None:
                decoded = decoded[:, self.seen]
            v = np.zeros((len(dirs), k), bool)
            for a in range(0, k, block):
                b = min(k, a + block)
                cos_i, rho = self._rho(a, b, d64, d32)
                v[:, a:b] = snapped(decoded[:, a:b], np.where(cos_i > 0, rho, f32(0)))
            if self.seen is None:
                planes[dirs] = np.packbits(v, axis=1)
            else:
                full = np.zeros((len(dirs), self.m), bool)
                full[:, self.seen] = v
                planes[dirs] = np.packbits(full, axis=1)
        return planes

    def _rho(self, a: int, b: int, d64: np.ndarray, d32: np.ndarray) -> tuple:
        """(cos_i, rho cos) of facing texels a..b at directions d (float64 and float32 copies)."""
        f32 = np.float32
        # (j, b - a), or (j, 1) where these texels share one normal and one roughness (a flat face)
        cos_i = d32 @ self.normals_t[:, a:a + 1 if self._flat[a] == self._flat[b - 1] else b]
        # 1 + w.wo in float64, then float32, as ggx_slice_cos forms it
        half = np.add(d64 @ self.views64_t[:, a:b], 1.0, out=np.empty((len(d32), b - a), f32), casting="same_kind")
        return cos_i, _ggx_cos(cos_i, self.cos_o[a:b], half, self.a2[a:b], texels_along=1)

    def _part(self, start: int, stop: int, block: int, work: tuple, res: np.ndarray) -> None:
        """radiance's facing texels start..stop, into res[:, start:stop]."""
        f32 = np.float32
        weights_t, d64, d32, bits, decoded = work
        for a in range(start, stop, block):
            b = min(stop, a + block)
            if decoded:  # the decoded values of the facing texels: snapped once GGX is known
                v = None
            elif self.seen is None:
                byte = bits[:, a // 8:(b + 7) // 8]
                if not byte.any():
                    continue
                v = np.unpackbits(byte, axis=1, count=b - a)
            else:  # the bytes that hold these texels' bits, then their bits
                at = self.seen[a:b]
                lo = at[0] >> 3
                byte = bits[:, lo:(at[-1] >> 3) + 1]
                if not byte.any():
                    continue
                v = np.unpackbits(byte, axis=1).take(at - 8 * lo, axis=1)
            cos_i, rho = self._rho(a, b, d64, d32)
            if v is None:  # the bits' 0 below the horizon is cos_i's sign here
                v = snapped(bits[:, a:b], np.where(cos_i > 0, rho, f32(0)))
            rho *= v
            np.matmul(weights_t, rho, out=res[:, a:b])


class GlossyTransport:
    """The glossy texels' V rho cos rows toward one camera, shaped like a BakeResult for the bases:
    `bases.make_shader(method, GlossyTransport(shader), floats)` compresses glossy transport the
    way the diffuse transport is compressed. Its results cover the glossy texels only; `scatter`
    puts them back in the bake's texel order."""

    def __init__(self, glossy: GlossyReferenceShader, cache: bool = True):
        """cache: build the shader's matrix at the first read when it fits (the bases and the fit
        read every row several times); False streams the rows (one pass: an encode toward a new
        view)."""
        self.glossy, self.cache = glossy, cache
        self.direction_res = glossy.n
        self.n_texels = len(glossy.active)
        self.albedo = glossy.tint[glossy.active]  # the tint plays the albedo's part
        self.facing = glossy.facing  # the rows of the other texels are 0
        self.has_diffuse = True

    def transport(self, start: int = 0, stop: int | None = None, dtype=np.float32, core: int = 0) -> np.ndarray:
        """The rows start..stop; core: a streamed read also works out their lobe cores of that size
        from the same GGX values (`GlossyReferenceShader.rows`)."""
        stop = self.n_texels if stop is None else stop
        if self.glossy.matrix is None and self.cache and self.glossy._fits:
            self.glossy.matrix = self.glossy.rows()
        if self.glossy.matrix is not None:
            return self.glossy.matrix[start:stop].astype(dtype, copy=False)
        return self.glossy.rows(start, stop, core).astype(dtype, copy=False)

    def core(self, start: int = 0, stop: int | None = None, size: int = 32) -> tuple:
        """GlossyReferenceShader.core of these texels."""
        return self.glossy.core(start, self.n_texels if stop is None else stop, size)

    def scatter(self, radiance: np.ndarray) -> np.ndarray:
        out = np.zeros((self.glossy.bake.n_texels, 3), np.float32)
        out[self.glossy.active] = radiance
        return out
