"""Compact bright light (a sun, a few lamps) shaded at its true directions with traced shadow rays.

A light smaller than a direction cell casts its shadow from the cell's centre when it goes through
the octahedral map, so the shadow edge lands a cell's angle off (docs/conventions.md, *Sun*). Here
such light leaves the map before it is resampled: `split` returns the rest of the map, which goes
through the basis as before, and a `Sun` of samples at the pixels' own directions with their own
energy. `SunTrace` shades the sun for every texel of a bake with shadow rays (four a texel, 4 + 16
along shadow edges) from points spread over the texel's footprint as Cycles' bake spreads its
samples, against the occluders the bake traced. The rest plus the sun is the whole map's light: `split` conserves
its energy exactly (to float rounding).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from . import envmap, raster, sphere
from .errors import InputError

# A pixel brighter than this many times the map's mean luminance (solid-angle weighted) may be a
# sun: its excess over that level leaves the map. At 100x the bundled maps give 0 (courtyard) to
# 110 (interior) such pixels, and their suns hold 22-55% of the light (docs/conventions.md, *Sun*).
SUN_FACTOR = 100.0
# A group of such pixels whose solid angle is at most this many direction cells is too compact for
# the cells and is traced; a larger one (a studio softbox at fine directions) is resolved by them.
SUN_MAX_CELLS = 2.0
# At most this many pixels are examined: a map with thousands of bright pixels (a city at night)
# traces its brightest ones, and the rest goes through the cells, with a note.
SUN_MAX_PIXELS = 2048
# Shadow rays a texel along a shadow edge, each from its own point of the texel's footprint (a
# 4 x 4 grid) toward a sample of the sun drawn in proportion to its energy; four elsewhere.
SUN_RAYS = 16
# GGX toward the sun never goes below this roughness: about one pixel of a 1024 x 512 map
ROUGHNESS_FLOOR = 0.08


@dataclass
class Sun:
    """The light taken out of an equirect map: `directions` (k, 3) in the map's frame (light from
    world direction d is the map's at q = R d, so a sample at q arrives from R^T q) and `energy`
    (k, 3) float64, each sample's radiance times its solid angle."""

    directions: np.ndarray
    energy: np.ndarray
    solid_angle: float = 0.0
    lights: int = 0
    notes: list = field(default_factory=list)  # warnings: bright pixels left to the cells
    summary: str = ""  # what was treated as a sun, for the operator's report

    def __len__(self) -> int:
        return len(self.directions)

    @property
    def total(self) -> np.ndarray:
        return self.energy.sum(axis=0) if len(self) else np.zeros(3)

    def world_directions(self, rotation_matrix) -> np.ndarray:
        """(k, 3) world directions under rotation R (sphere.euler_xyz_matrix): R^T q, row form q @ R."""
        r = np.eye(3) if rotation_matrix is None else sphere.nearest_rotation(rotation_matrix)
        d = self.directions @ r
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def _components(rows: np.ndarray, cols: np.ndarray, width: int) -> np.ndarray:
    """Labels of the 8-connected groups of pixels (rows, cols), the columns wrapping around."""
    index = {(int(r), int(c)): i for i, (r, c) in enumerate(zip(rows, cols))}
    label = np.full(len(rows), -1, np.int64)
    current = 0
    for start in range(len(rows)):
        if label[start] >= 0:
            continue
        label[start] = current
        stack = [start]
        while stack:
            i = stack.pop()
            r, c = int(rows[i]), int(cols[i])
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    j = index.get((r + dr, (c + dc) % width))
                    if j is not None and label[j] < 0:
                        label[j] = current
                        stack.append(j)
        current += 1
    return label


def split(equirect, n: int) -> tuple[np.ndarray, Sun]:
    """(rest, sun) of an equirect map for an n x n direction map: rest + the sun's pixels = the map.

    A pixel is a sun pixel when its luminance is above SUN_FACTOR times the map's mean and its
    8-connected group of such pixels spans at most SUN_MAX_CELLS cells of n x n; it gives the sun
    its excess over that level (its colour kept), so the rest stays below it. Bounded work: at most
    SUN_MAX_PIXELS pixels are examined, the brightest."""
    a = np.asarray(equirect, np.float32)[..., :3]
    h, w = a.shape[:2]
    lum = a @ envmap.LUMINANCE
    omega = envmap.row_solid_angles(h, w)
    empty = Sun(np.zeros((0, 3)), np.zeros((0, 3)))
    total = float((lum * omega[:, None]).sum())
    if not total > 0:
        return a, empty
    level = SUN_FACTOR * total / (4.0 * np.pi)
    flat = lum.ravel()
    above = np.flatnonzero(flat > level)
    notes = []
    if len(above) > SUN_MAX_PIXELS:
        keep = np.argpartition(-flat[above], SUN_MAX_PIXELS - 1)[:SUN_MAX_PIXELS]
        notes.append(f"{len(above)} pixels are over {SUN_FACTOR:g} times the mean: the brightest "
                     f"{SUN_MAX_PIXELS} are examined as a sun, the rest goes through the direction cells")
        above = above[keep]
    if not len(above):
        return a, empty
    rows, cols = np.divmod(above, w)
    label = _components(rows, cols, w)
    pixel_omega = omega[rows]
    group_omega = np.bincount(label, weights=pixel_omega)
    compact = group_omega <= SUN_MAX_CELLS * sphere.texel_solid_angle(n)
    take = compact[label]
    if not take.any():
        return a, empty
    rows, cols, pixel_omega = rows[take], cols[take], pixel_omega[take]
    value = a[rows, cols].astype(np.float64)
    excess = value * (1.0 - level / np.maximum(lum[rows, cols].astype(np.float64), 1e-300))[:, None]
    rest = a.copy()
    rest[rows, cols] = (value - excess).astype(np.float32)
    u = (cols + 0.5) / w
    v = 1.0 - (rows + 0.5) / h
    lights = int(compact.sum())
    share = float((excess @ envmap.LUMINANCE.astype(np.float64) * pixel_omega).sum()) / total
    summary = f"sun traced: {lights} compact light(s), {len(rows)} pixels, {share:.0%} of the light"
    sun = Sun(sphere.equirect_to_direction(u, v), excess * pixel_omega[:, None],
              solid_angle=float(pixel_omega.sum()), lights=lights, notes=notes, summary=summary)
    return rest, sun


def _ray_strata(count: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (4 + count, 2) in texels, strata (4 + count,)) of a texel's rays. The first four
    are the coarse pass: one at the centre of each quadrant of the texel, drawing the sun's
    quartile pi(b) (pi a fixed shuffle, so the points and the sun are not paired along one axis).
    The other `count` (a square, g x g) are the fine pass: the centres of a g x g grid over the
    texel, each drawing its own stratum of the sun in a fixed random order. Each pass is a
    stratified sample of both the footprint and the sun on its own (SunTrace uses one or the
    other for a texel, never a mix, so neither is biased toward a corner or a part of the sun)."""
    g = int(round(np.sqrt(count)))
    if count < 4 or g * g != count:
        raise InputError(f"sun rays a texel must be a square number of at least 4 (4, 9, 16, ...), got {count}")
    coarse = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])
    c = (np.arange(g) + 0.5) / g - 0.5
    du, dv = np.meshgrid(c, c)
    fine = np.stack([du.ravel(), dv.ravel()], axis=1)
    order = np.random.default_rng(0x53554E).permutation(count)
    return np.concatenate([coarse, fine]), np.concatenate([np.array([2, 0, 3, 1]), order])


@dataclass
class Rays:
    """A trace's rays, (m, 4 + R) each (the coarse pass's four, then the fine pass's R): n.w of the
    ray's direction (0 below the horizon), whether it reached the sun, its sun sample, and its
    weight's factor: 1/4 on the coarse rays of a texel that needed no more, 1/R on the fine rays of
    one that did, 0 on the others."""

    cos: np.ndarray
    lit: np.ndarray
    index: np.ndarray
    scale: np.ndarray
    energy: np.ndarray  # (k, 3): E_s / p_s, a ray's energy toward each sample at factor 1
    directions: np.ndarray  # (k, 3) float32 world directions of the samples
    sun_energy: np.ndarray | None = None  # (k, 3) float64: the samples' own E_s

    def weighted(self) -> np.ndarray:
        """(m, R) float32: cos times lit times the factor, what a ray adds of its sample's energy."""
        return (self.cos * self.lit) * self.scale


class SunTrace:
    """Shadow rays toward a Sun for every texel of a bake (`bake.can_trace_sun`): SUN_RAYS a texel,
    from points over the texel's footprint (raster.footprint_points, as Cycles' bake samples a
    texel) offset along the face normal by the bake's ray offset, against the bake's occluders.

    Each ray draws a sample of the sun in proportion to its energy, stratified. Four rays a texel
    go first (_ray_strata); a texel whose four agree with each other and with its eight
    neighbours' (lit, or shadowed, throughout) is shaded from them, and only the others, along
    shadow edges and terminators, trace the fine pass's `rays` and are shaded from those."""

    def __init__(self, bake, rays: int = SUN_RAYS, threads: int | None = None):
        from .bake import make_occlusion

        if not bake.can_trace_sun:
            raise InputError(f"'{bake.object_name}': its bake holds no occluders to trace the sun against: bake again")
        self.rays = int(rays)
        self.offsets, self.strata = _ray_strata(self.rays)
        points, face_normal = raster.footprint_points(bake.texel_index, bake.texture_size, bake.texel_triangle,
                                                      bake.receiver_uv, bake.receiver_positions, self.offsets)
        face_normal = np.where((np.einsum("nc,nc->n", face_normal, bake.normal) < 0)[:, None],
                               -face_normal, face_normal)
        self.origins = (points + bake.ray_offset * face_normal[:, None, :]).astype(np.float32)  # (m, R, 3)
        self.normal = np.asarray(bake.normal, np.float32)
        self.occlusion = make_occlusion(bake.occluder_triangles)
        # a per-texel shift of the sun's strata (a hash of the texel's index), fixed, so that
        # neighbouring texels sample the sun at other points and a relight is deterministic
        t = np.asarray(bake.texel_index, np.uint64)
        self.shift = (((t * np.uint64(2654435761)) % np.uint64(1 << 32)).astype(np.float64) / 2.0 ** 32)
        self.threads = 1 if self.occlusion.name != "embreex" else max(1, min(2, _cores() if threads is None
                                                                              else threads))
        self.n_texels = len(self.origins)
        size = bake.texture_size
        self._grid = (size, np.asarray(bake.texel_index, np.int64))
        self._held = None  # (sun, index, energy) of the last sun: its samples do not turn with it
        self.last_rays = 0  # rays cast by the last trace

    def _samples(self, sun: Sun) -> tuple[np.ndarray, np.ndarray]:
        """(index (m, R) of each ray's sun sample, energy (k, 3) of a ray toward each sample): the
        rays draw samples in proportion to their luminance, stratified, so that sum_j energy_j V_j
        estimates sum_s E_s V_s without bias."""
        held = self._held
        if held is not None and held[0] is sun:
            return held[1], held[2]
        lum = np.maximum(sun.energy @ envmap.LUMINANCE.astype(np.float64), 0.0)
        if not lum.sum() > 0:
            lum = np.ones(len(sun))
        cdf = np.cumsum(lum) / lum.sum()
        # each pass's strata over [0, 1): the coarse rays' quartiles, the fine rays' R strata
        size = np.array([4] * 4 + [self.rays] * self.rays, np.float64)
        strata = (self.strata[None, :] + self.shift[:, None]) / size[None, :]  # (m, 4 + R) in [0, 1)
        index = np.minimum(np.searchsorted(cdf, strata, side="right"), len(sun) - 1).astype(np.int32)
        p = lum / lum.sum()
        with np.errstate(divide="ignore", invalid="ignore"):
            energy = np.where(p[:, None] > 0, sun.energy / p[:, None], 0.0).astype(np.float32)
        self._held = (sun, index, energy)
        return index, energy

    def _cast(self, lit, cos, index, dirs, texels, rays) -> None:
        """Trace rays `rays` of texels `texels` that lie above the horizon; write lit[texels, rays]."""
        c = cos[np.ix_(texels, rays)]
        up_t, up_r = np.nonzero(c > 0)
        if not len(up_t):
            return
        tt, rr = texels[up_t], np.asarray(rays)[up_r]
        origins = self.origins[tt, rr]
        directions = dirs[index[tt, rr]]
        hit = np.empty(len(tt), bool)
        bounds = np.linspace(0, len(tt), self.threads + 1).astype(int)

        def run(a, b):
            hit[a:b] = self.occlusion.occluded(origins[a:b], directions[a:b])

        if self.threads > 1 and len(tt) > 8192:
            with ThreadPoolExecutor(self.threads) as pool:
                list(pool.map(run, bounds[:-1], bounds[1:]))
        else:
            run(0, len(tt))
        lit[tt, rr] = ~hit
        self.last_rays += len(tt)

    def _uneven(self, state: np.ndarray) -> np.ndarray:
        """(m,) bool: texels whose coarse state (0 dark, 1 lit, 2 mixed) is mixed or differs from
        one of its eight neighbours' in the texture (uncovered texels are no neighbours)."""
        size, index = self._grid
        grid = np.full((size + 2, size + 2), -1, np.int8)
        rows, cols = index // size + 1, index % size + 1
        grid[rows, cols] = state
        out = state == 2
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    other = grid[rows + dr, cols + dc]
                    out |= (other >= 0) & (other != state)
        return out

    def trace(self, sun: Sun, rotation_matrix) -> Rays:
        """The rays toward `sun` under the rotation (sphere.euler_xyz_matrix). Rays below a texel's
        horizon are not traced (their cos is 0)."""
        self.last_rays = 0
        if not len(sun):  # a sunless map traces nothing
            m = self.n_texels
            k = 4 + self.rays
            return Rays(np.zeros((m, k), np.float32), np.zeros((m, k), bool),
                        np.zeros((m, k), np.int32), np.zeros((m, k), np.float32),
                        np.zeros((1, 3), np.float32), np.zeros((0, 3), np.float32))
        dirs = sun.world_directions(rotation_matrix).astype(np.float32)
        index, energy = self._samples(sun)
        cos = np.take_along_axis(self.normal @ dirs.T, index, axis=1)  # (m, R)
        np.maximum(cos, 0.0, out=cos)
        lit = np.zeros(cos.shape, bool)
        everything = np.arange(self.n_texels)
        coarse = np.arange(4)
        self._cast(lit, cos, index, dirs, everything, coarse)
        seen = (lit[:, :4] & (cos[:, :4] > 0)).sum(axis=1)
        state = np.where(seen == 0, 0, np.where(seen == 4, 1, 2)).astype(np.int8)
        fine = np.nonzero(self._uneven(state))[0]
        scale = np.zeros(cos.shape, np.float32)
        scale[:, :4] = 0.25
        if len(fine):  # a texel a shadow edge or a terminator crosses: its fine pass alone
            self._cast(lit, cos, index, dirs, fine, np.arange(4, 4 + self.rays))
            scale[fine, :4] = 0.0
            scale[fine, 4:] = 1.0 / self.rays
        return Rays(cos, lit, index, scale, energy, dirs, np.asarray(sun.energy, np.float64))

    @staticmethod
    def _fraction(weights: np.ndarray, lit: np.ndarray) -> np.ndarray:
        """(m,) the share of a texel's rays' weight that reaches the sun (0 where it has none)."""
        total = weights.sum(axis=1)
        seen = (weights * lit).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(total > 0, seen / np.where(total > 0, total, 1.0), 0.0).astype(np.float32)

    def _unoccluded(self, rays: Rays, normal: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """(m, 3) sum_s E_s max(0, n.w_s), exact: n . (sum_s E_s w_s) where every sample is above a
        texel's horizon (a cone test around the samples' mean direction), sample by sample where
        some may be below it."""
        d = rays.directions.astype(np.float64)
        e = rays.sun_energy
        n = np.asarray(normal, np.float64)
        out = n @ (d.T @ e)  # (m, 3)
        mean = (e @ envmap.LUMINANCE.astype(np.float64)) @ d
        mean = mean / max(np.linalg.norm(mean), 1e-300)
        spread = float(np.arccos(np.clip((d @ mean).min(), -1.0, 1.0)))
        near = np.nonzero(n @ mean < np.sin(min(spread, np.pi / 2)) + 1e-6)[0]
        for a in range(0, len(near), chunk):
            rows = near[a:a + chunk]
            out[rows] = np.maximum(n[rows] @ d.T, 0.0) @ e
        return out

    def diffuse(self, rays: Rays) -> np.ndarray:
        """(m, 3) irradiance / pi from the sun, without albedo: sum_s E_s V_s max(0, n.w_s) / pi,
        averaged over the texel's footprint, as the unoccluded sum (exact) times the share of the
        rays' weight that reaches the sun. The rays draw samples in proportion to luminance, and a
        sun's pixels differ in colour (a white core, an orange rim): weighting each ray by its
        sample's colour would put that colour's noise into every sunlit texel, where this is exact
        wherever a texel sees all of the sun or none of it."""
        if rays.sun_energy is None or not len(rays.directions):
            return np.zeros((len(rays.cos), 3), np.float32)
        share = self._fraction(rays.cos * rays.scale, rays.lit)
        out = (self._unoccluded(rays, self.normal) * share[:, None] / np.pi).astype(np.float32)
        return out

    def glossy(self, rays: Rays, rows: np.ndarray, views: np.ndarray, roughness: np.ndarray,
               exact_samples: int = 256, chunk: int = 2048) -> np.ndarray:
        """(len(rows), 3) GGX radiance from the sun toward the camera, without tint, for texels
        `rows` (their unit view directions `views` and roughness): sum_s E_s V_s rho(w_s, wo) n.w_s,
        with rho as docs/conventions.md's *Glossy* (glossy._ggx_cos), as the unoccluded sum times
        the share of the rays' rho-weighted weight that reaches the sun (as `diffuse`). The
        unoccluded sum is exact up to `exact_samples` sun samples, estimated from the rays above
        that. The sun's directions are its pixels' own, so no direction cell floors the roughness;
        ROUGHNESS_FLOOR keeps a mirror from aliasing between the sun's samples."""
        from .glossy import _ggx_cos

        if not len(rows) or rays.sun_energy is None or not len(rays.directions):
            return np.zeros((len(rows), 3), np.float32)
        f32 = np.float32
        views = np.asarray(views, np.float64)
        normal = self.normal[rows]
        cos_o = np.einsum("mc,mc->m", normal, views.astype(f32)).astype(f32)
        a2 = np.maximum(np.asarray(roughness, f32), f32(ROUGHNESS_FLOOR)) ** 4
        d64 = rays.directions.astype(np.float64)

        def rho_cos(cos_i, half, at):
            r = _ggx_cos(cos_i.astype(f32), cos_o[at], half.astype(f32), a2[at])
            r[cos_i <= 0] = 0.0
            r[cos_o[at] <= 0] = 0.0  # seen from behind: nothing toward the camera, as the reference
            return r

        index = rays.index[rows]
        half = np.take_along_axis(views @ d64.T + 1.0, index, axis=1)
        every = np.arange(len(rows))
        weight = rho_cos(rays.cos[rows], half, every) * rays.scale[rows]
        share = self._fraction(weight, rays.lit[rows])
        if len(rays.directions) <= exact_samples:
            unoccluded = np.empty((len(rows), 3), np.float64)
            for a in range(0, len(rows), chunk):
                at = every[a:a + chunk]
                cos_i = normal[at].astype(np.float64) @ d64.T
                unoccluded[at] = rho_cos(cos_i, views[at] @ d64.T + 1.0, at) @ rays.sun_energy
        else:  # many samples: the rays' own estimate of the unoccluded sum
            unoccluded = np.stack([(weight * rays.energy[:, c][index]).sum(axis=1) for c in range(3)], axis=1)
        return (unoccluded * share[:, None]).astype(np.float32)


def _cores() -> int:
    import os

    return os.cpu_count() or 1
