"""Environment lighting: reading equirect HDRs and resampling them to octahedral maps.

Resampling splats area-weighted sub-pixels of the equirect image into the octahedral texels, so the
integral of the light is preserved exactly (to float rounding): sum_texels L * 4pi/N^2 equals
sum_pixels L * dOmega_pixel, however small and bright a sun is. Point lookups would not.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import sphere
from .errors import InputError

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)  # Rec. 709, linear RGB


@dataclass
class Sanitized:
    radiance: np.ndarray  # (H, W, 3) float32, finite, >= 0
    nonfinite: int  # texels that were NaN or +-Inf, now 0
    negative: int  # texels below 0 (compression ringing), now 0


def sanitize(equirect) -> Sanitized:
    """Documented handling of bad texels: NaN, +-Inf and negative values become 0 and are counted.
    A map one texel high or wide (a 1 x 1 constant colour) is repeated to two, as Blender's
    sampling of it reads: the same value along that axis."""
    a = np.asarray(equirect, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] < 3:
        raise InputError(f"environment must be an H x W x 3 (or 4) image, got an array of shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"environment is an empty image ({a.shape[1]} x {a.shape[0]} pixels)")
    a = a[..., :3]
    bad = ~np.isfinite(a)
    neg = a < 0
    nonfinite = int(np.any(bad, axis=2).sum())  # counted before a short axis is repeated: the file's texels
    negative = int(np.any(neg & ~bad, axis=2).sum())
    if nonfinite or negative:
        a = np.where(bad | neg, np.float32(0.0), a)
    if a.shape[0] < 2 or a.shape[1] < 2:
        a = np.repeat(np.repeat(a, 2 if a.shape[0] < 2 else 1, axis=0), 2 if a.shape[1] < 2 else 1, axis=1)
    return Sanitized(np.ascontiguousarray(a), nonfinite, negative)


def read_exr(path: str) -> np.ndarray:
    """An EXR file -> (H, W, 3) float32 equirect, row 0 at the top."""
    try:
        import OpenEXR
    except ImportError as e:  # pragma: no cover - depends on the install
        raise InputError("the OpenEXR module is missing: install it from the NBF preferences") from e
    if not os.path.isfile(path):
        raise InputError(f"environment file not found: {path}")
    from .io import quiet_output

    try:
        with quiet_output(), OpenEXR.File(path) as f:
            channels = f.channels()
            if "RGB" in channels:
                px = channels["RGB"].pixels
            elif "RGBA" in channels:
                px = channels["RGBA"].pixels[..., :3]
            elif all(c in channels for c in "RGB"):
                px = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
            elif "RY" in channels or "BY" in channels:  # luminance and (subsampled) chroma
                raise InputError(f"{os.path.basename(path)} stores its colour as luminance and chroma (Y, RY, BY): "
                                 "save it as RGB")
            elif "Y" in channels:  # a grey (luminance) map
                y = np.asarray(channels["Y"].pixels, np.float32)
                px = np.repeat(y.reshape(y.shape[:2] + (1,)), 3, axis=-1)
            else:
                # a layer of colour ("diffuse.R/G/B"), which the binding reads as one channel
                # "diffuse" of 3 or 4 values: the map where there is one; of several, none is
                rgb = [name for name, c in channels.items() if np.ndim(c.pixels) == 3 and c.pixels.shape[2] >= 3]
                if len(rgb) != 1:
                    raise InputError(f"{os.path.basename(path)} has no RGB channels"
                                     f"{' but layers ' + ', '.join(rgb) + ': keep one of them' if rgb else ''} "
                                     f"({', '.join(channels)})")
                px = channels[rgb[0]].pixels[..., :3]
            return np.asarray(px, dtype=np.float32)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"cannot read {os.path.basename(path)} as OpenEXR: {e}") from e


def row_solid_angles(rows: int, cols: int) -> np.ndarray:
    """(rows,) float64: the exact solid angle of one pixel in each row of a rows x cols equirect map,
    (2 pi / cols) (sin(lat_top) - sin(lat_bottom))."""
    lat_edges = np.pi * (0.5 - np.arange(rows + 1) / rows)
    return (2.0 * np.pi / cols) * (np.sin(lat_edges[:-1]) - np.sin(lat_edges[1:]))


def default_supersample(height: int, n: int, width: int | None = None) -> tuple[int, int]:
    """Sub-pixels (down, across) each equirect pixel when resampling a map `height` rows high (and
    `width` columns wide, 2 x height by default) to n x n.

    Each sub-pixel lands whole in one texel, so a texel's area is quantised by the sub-pixel
    grid: aim for 16 sub-pixels across a texel (about 1-2% per-texel error on smooth maps, none
    on the integral), at 2 to 4 a pixel side to bound the cost. Where that leaves fewer than 8
    sub-pixels across a texel (a map whose pixels are more than half a texel across: a small map,
    a fine octahedral map), it takes 8: with 4x4 a pixel, an 8 x 16 map at 32^2 directions left 96
    of 1024 texels black, and a uniform 128 x 256 map came out between 0.66 and 1.37 at 128^2
    (0.88 to 1.11 with 8 across). Where that sets it (more than 4 a side) it costs 100 to 130 n^2
    sub-pixels for a 2:1 map of any size (a 1024 x 8 one takes 227 n^2 at 256^2, 4 a side down its
    short pixels); the bundled maps (512 rows) keep 2x2 to 4x4 up to 256^2. Each axis counts its own pixel
    side, a pixel's height (pi / rows) and its width at the equator (2 pi / columns): the same for
    a map twice as wide as high, and a map far from 2:1 is not oversampled along its short side."""
    width = 2 * height if width is None else width
    texel = np.sqrt(sphere.texel_solid_angle(n))

    def side(pixel):
        across = pixel / texel  # how many texels one pixel side spans
        return int(np.clip(np.ceil(16.0 * across), 2, max(4, np.ceil(8.0 * across))))

    return side(np.pi / height), side(2 * np.pi / width)


def _axes(s) -> tuple[int, int]:
    """A supersampling, one number for both axes or (down, across), as (down, across)."""
    return (int(s), int(s)) if np.isscalar(s) else (int(s[0]), int(s[1]))


def jittered_subpixels(height: int, width: int, s):
    """The sub-pixels `equirect_to_octahedral` resamples a height x width map with, s x s a pixel
    (or s = (down, across)): yields (r0, r1, u, v) for bands of sub-pixel rows r0..r1, u and v
    (r1 - r0, width * across) their equirect coordinates. Stratified jitter inside each sub-pixel
    turns the aliasing of the sub-pixel grid against the texel edges into noise that averages out;
    the seed is fixed, so every caller sees the same sub-pixels (lightcode's sun is resampled
    exactly so)."""
    sr, sc = _axes(s)
    rows, cols = height * sr, width * sc
    u = (np.arange(cols) + 0.5) / cols
    v = 1.0 - (np.arange(rows) + 0.5) / rows
    band = max(1, 262144 // cols)  # one source row band at a time keeps memory at O(cols * s)
    rng = np.random.default_rng(0x4E4246)
    for r0 in range(0, rows, band):
        r1 = min(rows, r0 + band)
        uu, vv = np.meshgrid(u, v[r0:r1])
        uu = uu + (rng.random(uu.shape) - 0.5) / cols
        vv = vv + (rng.random(vv.shape) - 0.5) / rows
        yield r0, r1, uu, vv


def equirect_to_octahedral(equirect, n: int, rotation_matrix=None, supersample=None) -> np.ndarray:
    """Resample an equirect map to an n x n octahedral map of radiance, (n*n, 3) float32.

    With rotation matrix R (sphere.euler_xyz_matrix), texel d receives the map's light at q = R d:
    each sub-pixel seen at map direction q lands in the texel of world direction R^T q.
    `supersample`: sub-pixels a pixel side, or (down, across); default_supersample's by default.
    """
    a = np.asarray(equirect, dtype=np.float32)
    h, w = a.shape[:2]
    sr, sc = _axes(default_supersample(h, n, w) if supersample is None else supersample)
    cols = w * sc
    row_omega = row_solid_angles(h * sr, cols)  # of one sub-pixel
    out = np.zeros((n * n, 3), dtype=np.float64)
    r_t = None if rotation_matrix is None else sphere.nearest_rotation(rotation_matrix).T
    for r0, r1, uu, vv in jittered_subpixels(h, w, (sr, sc)):
        q = sphere.equirect_to_direction(uu.ravel(), vv.ravel())
        d = q if r_t is None else q @ r_t.T  # d = R^T q, row-vector form q @ R
        idx = sphere.direction_to_texel(d, n)
        src = a[(np.arange(r0, r1) // sr)][:, np.arange(cols) // sc]  # (r1-r0, cols, 3)
        weight = np.repeat(row_omega[r0:r1], cols)
        for c in range(3):
            out[:, c] += np.bincount(idx, weights=src[..., c].ravel() * weight, minlength=n * n)
    return (out / sphere.texel_solid_angle(n)).astype(np.float32)


def equirect_integral(equirect) -> np.ndarray:
    """sum over pixels of L * dOmega, (3,) float64: what a resampled map must preserve."""
    a = np.asarray(equirect, dtype=np.float64)
    h, w = a.shape[:2]
    omega = row_solid_angles(h, w)
    return np.einsum("hwc,h->c", a[..., :3], omega)


def octahedral_integral(radiance, n: int) -> np.ndarray:
    return np.asarray(radiance, dtype=np.float64).sum(axis=0) * sphere.texel_solid_angle(n)


def bundled_hdri_dir() -> str | None:
    """Folder of Blender's bundled studio-light HDRIs, found without importing bpy."""
    import importlib.util

    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    roots = list(spec.submodule_search_locations or []) if spec else []
    for root in roots:
        for entry in sorted(os.listdir(root)):
            p = os.path.join(root, entry, "datafiles", "studiolights", "world")
            if os.path.isdir(p):
                return p
    return None


TRAINING_HDRIS = ("city", "courtyard", "forest", "interior", "studio")
EVALUATION_HDRIS = ("sunrise", "sunset", "night")


def bundled_hdri(name: str) -> str:
    folder = bundled_hdri_dir()
    if folder is None:
        raise InputError("Blender's bundled HDRIs were not found: pass --env FILE.exr")
    path = os.path.join(folder, f"{name}.exr")
    if not os.path.isfile(path):
        raise InputError(f"no bundled HDRI named {name!r} in {folder}")
    return path


class FastRotation:
    """Rotated octahedral light maps in milliseconds, for live updates while a rotation is dragged.

    The environment is splatted once, exactly, into an octahedral map `oversample` times finer than
    the target. Its brightest texels (a sun) are kept apart and splatted, with their exact energy,
    into the target texel that each lands in after the rotation. The rest, dim and smooth, is
    gathered: a rotated target texel is the mean of `oversample`^2 lookups of the fine map at R d,
    d spread evenly over the texel. Each rotation costs a gather, not a full splat. Renders and
    nbf.shade use the exact `equirect_to_octahedral`.
    """

    def __init__(self, equirect, n: int, oversample: int | None = None, bright_fraction: float = 1 / 256,
                 preserve_energy: bool = False):
        # 4x4 lookups a texel at 32^2, 2x2 from 64^2 on: at 64^2 that is 1 ms a rotation instead
        # of 3.5, for a shading error against the exact resample of about 1% instead of 0.4% on
        # the training HDRIs. Below 32^2 the fine map stays 128^2 (8x8 lookups at 16^2, 16x16 at
        # 8^2): a coarser one put an 8^2 shade 2.6% off the full splat
        if oversample is None:
            oversample = max(2, min(16, 128 // n))
        self.n = n
        self.fine_n = n * oversample
        fine = equirect_to_octahedral(equirect, self.fine_n)
        luminance = fine @ LUMINANCE
        m = max(1, int(bright_fraction * len(fine)))
        self.bright_index = np.argpartition(-luminance, m - 1)[:m]
        self.bright_dirs = sphere.texel_directions(self.fine_n)[self.bright_index].astype(np.float64)
        # energy of each bright fine texel, expressed as radiance over one target texel
        self.bright_value = fine[self.bright_index] * np.float32(oversample ** -2)
        fine[self.bright_index] = 0.0
        self.fine = fine
        g = (np.arange(n * oversample) + 0.5) / (n * oversample)
        u, v = np.meshgrid(g, g)
        d = sphere.equal_area_square_to_sphere(u, v)  # (n*k, n*k, 3), k x k per target texel
        k = oversample
        self.sub = d.reshape(n, k, n, k, 3).transpose(0, 2, 1, 3, 4).reshape(n * n, k * k, 3)
        self.k2 = k * k
        # preserve_energy: each rotation's map is scaled, a colour at a time, to the equirect's
        # integral, which the gather alone keeps to 0.1-0.5% (the bright texels' splat is exact)
        self.integral = equirect_integral(equirect) if preserve_energy else None

    def light(self, rotation_matrix) -> np.ndarray:
        r = sphere.nearest_rotation(rotation_matrix)
        q = self.sub.reshape(-1, 3) @ r.T  # R d for every sub-direction
        idx = sphere.direction_to_texel(q, self.fine_n)
        # the mean in float64: summed in float32, k^2 texels of a light near float32's limit
        # (1e38) would overflow before the division
        light = self.fine[idx].reshape(self.n * self.n, self.k2, 3).mean(axis=1, dtype=np.float64)
        # map direction q lands at world direction R^T q (row form: q @ R)
        target = sphere.direction_to_texel(self.bright_dirs @ r, self.n)
        for c in range(3):
            light[:, c] += np.bincount(target, weights=self.bright_value[:, c], minlength=self.n * self.n)
        if self.integral is not None:
            have = octahedral_integral(light, self.n)
            light *= np.where(have > 0, self.integral / np.where(have > 0, have, 1.0), 1.0)
        return light.astype(np.float32)
