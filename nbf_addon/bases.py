"""Classic bases for the double product integral (light x transport): SH, Haar, PCA, SG; and Haar
as a triple product (light x visibility x BRDF slice, Ng et al. 2004: HAAR_TPI).

Every method turns a bake into per-texel coefficients once (`prepare`) and relights with one
small product per texel (`shade`). Storage is counted in floats per texel, as the paper counts:
- SH of order l: (l + 1)^2 coefficients;
- Haar top-k: 2 floats a kept coefficient (value and index), non-linear per texel;
- PCA of the scene's transport (Sloan 2003, unclustered): K coefficients (the K basis maps are
  shared by all texels and not counted per texel);
- spherical Gaussians: 4 floats a lobe (axis, sharpness, amplitude), isotropic;
- Haar as a triple product: 2 floats a kept coefficient of V and as many of the BRDF slice
  (Budget/4 coefficients each), the BRDF's counted although it follows from the geometry.
The light is projected in full each relight; rotation re-projects the rotated light, which is
what `envmap.equirect_to_octahedral` produces.
"""
from __future__ import annotations

import math

import numpy as np

from . import linalg, sphere
from .bake import BakeResult
from .errors import InputError


# ---------------------------------------------------------------- spherical harmonics
def real_sh(order: int, dirs: np.ndarray) -> np.ndarray:
    """Orthonormal real SH Y_lm for l <= order at unit directions (M, 3) -> (M, (order+1)^2).

    Index l*l + l + m. Associated Legendre functions by the standard stable recurrences
    (Press et al., Numerical Recipes 6.7), with the Condon-Shortley phase.
    """
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    phi = np.arctan2(y, x)
    ct = np.clip(z, -1.0, 1.0)
    st = np.sqrt(np.maximum(0.0, 1.0 - ct * ct))
    out = np.zeros((len(d), (order + 1) ** 2))
    pmm = np.ones_like(ct)
    for m in range(order + 1):
        if m > 0:
            pmm = pmm * (-(2 * m - 1)) * st
        plm_prev, plm = None, pmm
        for l in range(m, order + 1):
            if l == m + 1:
                plm_prev, plm = plm, ct * (2 * m + 1) * pmm
            elif l > m + 1:
                plm_prev, plm = plm, ((2 * l - 1) * ct * plm - (l + m - 1) * plm_prev) / (l - m)
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.exp(math.lgamma(l - m + 1) - math.lgamma(l + m + 1)))
            if m == 0:
                out[:, l * l + l] = k * plm
            else:
                out[:, l * l + l + m] = math.sqrt(2) * k * plm * np.cos(m * phi)
                out[:, l * l + l - m] = math.sqrt(2) * k * plm * np.sin(m * phi)
    return out


def sh_order_for(floats: int) -> int:
    """The largest order whose (order+1)^2 coefficients fit the budget (at least order 0)."""
    return max(0, int(math.isqrt(max(1, floats))) - 1)


def kept(method: str, n: int, floats: int) -> int:
    """What a compressed method keeps of a budget of `floats` a texel at n^2 directions: SH's
    order, PCA's basis size (before the cap at the texel count), the coefficients Haar keeps a
    texel (of V and of the BRDF slice each, as a triple product) or SG's lobes. Budgets with the
    same value build the same shader, so a cached one serves them all (operators/shade.py)."""
    if method == "SH":
        # no higher than the directions resolve: an order past direction_res - 2 fits the texels'
        # quadrature, not the sphere (on the training HDRIs the error grows from there: 3.7% at
        # order 6 against 3.8% at 7 at 8^2 directions, 1.3% at 14 against 1.6% at 15 at 16^2; the
        # default budget's order 12 at 8^2 directions gave 87%)
        return min(sh_order_for(floats), max(0, n - 2))
    if method == "PCA":
        return min(floats, n * n)
    if method == "HAAR":
        return max(1, min(n * n, floats // 2))
    if method == "HAAR_TPI":
        return max(1, min(n * n, floats // 4))
    if method == "SG":
        return max(1, floats // 4)
    raise InputError(f"unknown method {method!r}: one of {', '.join(METHODS)}")


# ---------------------------------------------------------------- Haar wavelets on the octahedral map
def haar2d(maps: np.ndarray) -> np.ndarray:
    """Orthonormal 2D Haar transform (pyramid, non-standard decomposition) of (B, N, N) maps, N a
    power of two."""
    a = np.array(maps, dtype=np.float64, copy=True)
    n = a.shape[-1]
    size = n
    while size > 1:
        h = size // 2
        blk = a[:, :size, :size]
        lo = (blk[:, :, 0::2] + blk[:, :, 1::2]) / math.sqrt(2)
        hi = (blk[:, :, 0::2] - blk[:, :, 1::2]) / math.sqrt(2)
        blk = np.concatenate([lo, hi], axis=2)
        lo = (blk[:, 0::2, :] + blk[:, 1::2, :]) / math.sqrt(2)
        hi = (blk[:, 0::2, :] - blk[:, 1::2, :]) / math.sqrt(2)
        a[:, :size, :size] = np.concatenate([lo, hi], axis=1)
        size = h
    return a


def ihaar2d(coeffs: np.ndarray) -> np.ndarray:
    a = np.array(coeffs, dtype=np.float64, copy=True)
    n = a.shape[-1]
    size = 2
    while size <= n:
        h = size // 2
        blk = a[:, :size, :size]
        lo, hi = blk[:, :h, :], blk[:, h:, :]
        rows = np.empty_like(blk)
        rows[:, 0::2, :] = (lo + hi) / math.sqrt(2)
        rows[:, 1::2, :] = (lo - hi) / math.sqrt(2)
        lo, hi = rows[:, :, :h], rows[:, :, h:]
        cols = np.empty_like(rows)
        cols[:, :, 0::2] = (lo + hi) / math.sqrt(2)
        cols[:, :, 1::2] = (lo - hi) / math.sqrt(2)
        a[:, :size, :size] = cols
        size *= 2
    return a


# ---------------------------------------------------------------- the shaders
# A light brighter than this (2^64, about 1.8e19) is relit scaled down by a power of two
# (BasisShader.shade): the relights' coefficients and sums reach many times the light, which
# near float32's limit (about 3.4e38) overflows.
LIGHT_SCALE_ABOVE = 2.0 ** 64


def check_finite(radiance: np.ndarray, name: str) -> np.ndarray:
    """radiance, once every value is finite; otherwise the one-line error that Shade, the live
    pass and the command line give before anything is written (docs/robustness.md). An
    environment is sanitised and scaled before the products, so what is left here is a radiance
    past float32's range or a file that holds non-finite values."""
    bad = ~np.isfinite(radiance)
    if np.any(bad):
        count = int(np.count_nonzero(bad.any(axis=-1))) if radiance.ndim > 1 else int(np.count_nonzero(bad))
        raise InputError(f"'{name}': the shaded radiance is not finite at {count} texel(s) (past float32's "
                         "range, about 3.4e38): nothing was written; use a dimmer environment")
    return radiance


class BasisShader:
    """Common interface: prepare once from a bake, then shade(light (N^2, 3)) -> (n_texels, 3)."""

    method = ""

    def __init__(self, bake: BakeResult, floats: int):
        if floats < 1:
            raise InputError(f"a budget of {floats} floats per texel is too small")
        self.bake = bake
        self.n = bake.direction_res
        self.floats = floats
        self.omega = sphere.texel_solid_angle(self.n)

    def shade(self, light):
        """light (N^2, 3) -> (n_texels, 3) float32 outgoing radiance.

        A light brighter than LIGHT_SCALE_ABOVE is scaled down by a power of two before the
        relight, and its result scaled back up: the projections and their sums run
        through coefficients larger than the light (a Haar coefficient is up to N times its
        light), so an environment of 1e38 (1e37 for SH) overflowed to Inf or NaN, where
        REFERENCE's single product stayed finite (docs/robustness.md). A power of two scales
        exactly, so the result is that of the light as given, and a dimmer light is relit as
        before, bit for bit."""
        light = self._check(light)
        peak = float(np.max(np.abs(light))) if light.size else 0.0
        if not peak > LIGHT_SCALE_ABOVE:  # NaN too: a light map is sanitised before it gets here
            return self._relight(light)
        exponent = math.frexp(peak)[1]
        with np.errstate(over="ignore"):  # a result past float32 is refused by check_finite
            return np.ldexp(self._relight(np.ldexp(light, -exponent)), exponent).astype(np.float32, copy=False)

    def _relight(self, light):
        raise NotImplementedError

    def _check(self, light):
        light = np.asarray(light, dtype=np.float32)
        if light.shape != (self.n * self.n, 3):
            raise InputError(f"light map has shape {light.shape}, the bake needs ({self.n * self.n}, 3)")
        return light

    def _chunks(self, size=2048):
        for a in range(0, self.bake.n_texels, size):
            yield a, min(self.bake.n_texels, a + size)

    def _project(self, basis: np.ndarray) -> "linalg.DenseRows":
        """Each texel's transport projected on basis (N^2, K), times dOmega, for a dense relight
        that skips the texels whose coefficients are all 0 (`linalg.DenseRows`)."""
        coeffs = np.empty((self.bake.n_texels, basis.shape[1]), np.float32)
        for a, b in self._chunks():
            coeffs[a:b] = self.bake.transport(a, b) @ basis * np.float32(self.omega)
        return linalg.DenseRows(coeffs)

    @property
    def coeffs(self) -> np.ndarray:
        """The dense bases' coefficients of every texel (n_texels, K)."""
        return self.dense.full()


class SHShader(BasisShader):
    method = "SH"

    def __init__(self, bake, floats):
        super().__init__(bake, floats)
        self.order = kept(self.method, self.n, floats)
        self.floats_used = (self.order + 1) ** 2
        self.basis = real_sh(self.order, sphere.texel_directions(self.n)).astype(np.float32)  # (N^2, K)
        self.basis_t = np.ascontiguousarray(self.basis.T)
        self.dense = self._project(self.basis)

    def _relight(self, light):
        # both projections carry dOmega: Y is orthonormal over the sphere, not over texels
        light_coeffs = self.dense.project(self.basis_t, self._check(light)) * np.float32(self.omega)  # (K, 3)
        return linalg.tinted(self.bake.albedo, self.dense.dot(light_coeffs))


class PCAShader(BasisShader):
    """Uncentred PCA of the scene's transport rows: the K leading right singular vectors."""

    method = "PCA"

    def __init__(self, bake, floats):
        super().__init__(bake, floats)
        k = min(kept(self.method, self.n, floats), bake.n_texels)
        # the eigenvectors are kept on the bake, so other budgets of the same bake reuse them
        v = getattr(bake, "_pca_eigenvectors", None)
        if v is None or v.shape[1] < k:
            v = self._exact(bake) if self.n * self.n <= 4096 else self._randomized(bake, max(k, 192))
            bake._pca_eigenvectors = v
        self.basis = np.ascontiguousarray(v[:, :k], dtype=np.float32)  # (N^2, K) orthonormal
        self.basis_t = np.ascontiguousarray(self.basis.T)  # the relight projects the light with it
        self.floats_used = k
        self.dense = self._project(self.basis)

    def _exact(self, bake) -> np.ndarray:
        """All eigenvectors of the N^2 x N^2 Gram matrix, largest first (N^2 <= 4096: seconds)."""
        gram = np.zeros((self.n * self.n,) * 2, dtype=np.float64)
        for a, b in self._chunks():
            t = bake.transport(a, b).astype(np.float64)
            gram += t.T @ t
        return np.linalg.eigh(gram)[1][:, ::-1]

    def _randomized(self, bake, k: int, oversample: int = 16, power: int = 2) -> np.ndarray:
        """The k leading right singular vectors by randomized range finding (Halko et al. 2011),
        streaming the transport rows: memory O(N^2 k), not O(N^4)."""
        rng = np.random.default_rng(0)
        d = self.n * self.n
        q = np.linalg.qr(rng.standard_normal((d, min(d, k + oversample))))[0]
        for _ in range(power + 1):
            z = np.zeros_like(q)
            for a, b in self._chunks():
                t = bake.transport(a, b).astype(np.float64)
                z += t.T @ (t @ q)
            q = np.linalg.qr(z)[0]
        small = np.zeros((q.shape[1],) * 2)
        for a, b in self._chunks():
            tq = bake.transport(a, b).astype(np.float64) @ q
            small += tq.T @ tq
        w, u = np.linalg.eigh(small)
        return (q @ u[:, ::-1])[:, :k]

    def _relight(self, light):
        return linalg.tinted(self.bake.albedo, self.dense.dot(self.dense.project(self.basis_t, self._check(light))))


class HaarShader(BasisShader):
    """Non-linear Haar approximation: each texel keeps its k largest coefficients (2 floats each)."""

    method = "HAAR"

    def __init__(self, bake, floats):
        super().__init__(bake, floats)
        if self.n & (self.n - 1):
            raise InputError(f"Haar wavelets need a power-of-two direction_res (8, 16, 32, 64, 128 or 256), the "
                             f"bake has {self.n}: bake again or pick another method")
        n2 = self.n * self.n
        self.k = kept(self.method, self.n, floats)
        self.floats_used = 2 * self.k
        index = np.empty((bake.n_texels, self.k), np.int32)
        value = np.empty((bake.n_texels, self.k), np.float32)
        for a, b in self._chunks(1024):
            c = haar2d(bake.transport(a, b).reshape(-1, self.n, self.n)).reshape(b - a, n2)
            top = np.argpartition(-np.abs(c), self.k - 1, axis=1)[:, :self.k]
            index[a:b] = top
            value[a:b] = np.take_along_axis(c, top, axis=1) * self.omega
        self.sparse = linalg.SparseRows(value, index)  # each texel's kept coefficients; rows of zeros skipped

    def _relight(self, light):
        light = self._check(light)
        lc = haar2d(light.T.reshape(3, self.n, self.n)).reshape(3, -1).T.astype(np.float32)  # (N^2, 3)
        return linalg.tinted(self.bake.albedo, self.sparse.dot(lc))


class SGShader(BasisShader):
    """K isotropic spherical Gaussians per texel, G(w) = exp(lambda (mu.w - 1)), 4 floats each.

    Fitted by matching pursuit over a dictionary of lobes (axes on a coarser octahedral grid, four
    sharpnesses from 1.5 to 12 texels wide), then the K amplitudes are refitted by least squares.
    Pursuit runs once per bake on correlations (C = T A^T, updated with the dictionary's Gram
    matrix), so every budget reuses its greedy order.
    """

    method = "SG"

    def __init__(self, bake, floats):
        super().__init__(bake, floats)
        self.k = kept(self.method, self.n, floats)
        self.floats_used = 4 * self.k
        atoms = self._dictionary(self.n)  # (A, N^2), unit norm
        state = getattr(bake, "_sg_pursuit", None)
        if state is None or state[0].shape[1] < self.k:
            state = self._pursue(bake, atoms, max(self.k, 48))
            bake._sg_pursuit = state
        order, c0 = state
        idx = order[:, :self.k]
        gram = atoms @ atoms.T
        amplitude = np.empty((bake.n_texels, self.k), np.float32)
        ridge = 1e-6 * np.eye(self.k)  # the pursuit may pick a lobe twice
        for a, b in self._chunks(max(1, (1 << 24) // (self.k * self.k))):
            g = gram[idx[a:b, :, None], idx[a:b, None, :]] + ridge
            rhs = np.take_along_axis(c0[a:b], idx[a:b], axis=1)
            amplitude[a:b] = np.linalg.solve(g, rhs[..., None])[..., 0] * self.omega
        self.sparse = linalg.SparseRows(amplitude, idx.astype(np.int32))  # lobes; rows of zeros skipped
        self.atoms = atoms.astype(np.float32)

    @staticmethod
    def _dictionary(n: int) -> np.ndarray:
        m = max(4, n // 4)
        axes = sphere.texel_directions(m).astype(np.float64)
        dirs = sphere.texel_directions(n).astype(np.float64)
        texel = math.sqrt(sphere.texel_solid_angle(n))
        rows = []
        for width in (1.5, 3.0, 6.0, 12.0):
            lam = 1.0 / (width * texel) ** 2
            rows.append(np.exp(lam * (axes @ dirs.T - 1.0)))
        a = np.concatenate(rows)
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    def _pursue(self, bake, atoms, steps):
        order = np.empty((bake.n_texels, steps), np.int64)
        c0 = np.empty((bake.n_texels, len(atoms)), np.float64)
        gram = atoms @ atoms.T
        for a, b in self._chunks(1024):
            c = bake.transport(a, b).astype(np.float64) @ atoms.T
            c0[a:b] = c
            rows = np.arange(b - a)
            for step in range(steps):
                pick = np.argmax(np.abs(c), axis=1)
                amp = c[rows, pick]
                c -= amp[:, None] * gram[pick]
                order[a:b, step] = pick
        return order, c0

    def _relight(self, light):
        projected = linalg.tall_skinny(self.atoms, self._check(light))  # (A, 3): each lobe against the light
        return linalg.tinted(self.bake.albedo, self.sparse.dot(projected))


class HaarTPIShader(BasisShader):
    """Haar wavelets as a triple product (Ng et al. 2004): each texel keeps the k largest Haar
    coefficients of its visibility V and, apart, of its BRDF slice (max(0, n.w) / pi for a diffuse
    texel; rho cos toward the camera for a glossy one), 2 floats a kept coefficient each: 4k floats
    a texel. Its integral with the light is that of the two truncated functions' product,
    sum_p L_p V_k,p rho_k,p. For a fixed view the product's Haar coefficients are formed once
    (their nonzeros are what the triple-product rules sum: V's nodes under rho's coarser ones,
    rho's under V's, and their shared ancestors), so a relight is one sparse dot product with the
    light's Haar coefficients over each texel's nonzeros. The light is kept whole, where Ng et al. truncate it too. HAAR, by contrast,
    truncates the product V rho itself: at a fixed view the stronger of the two at most budgets,
    with no V kept apart for a BRDF to change against."""

    method = "HAAR_TPI"

    def __init__(self, bake, floats, chunk: int | None = None):
        super().__init__(bake, floats)
        if self.n & (self.n - 1):
            raise InputError(f"Haar wavelets need a power-of-two direction_res (8, 16, 32, 64, 128 or 256), the "
                             f"bake has {self.n}: bake again or pick another method")
        n, n2 = self.n, self.n * self.n
        chunk = chunk or max(1, (1 << 21) // n2)  # float64 maps of 16 MB a chunk: 512 texels at 64^2
        self.k = kept(self.method, self.n, floats)
        self.floats_used = 4 * self.k
        parts, width = [], 1
        for a, b in self._chunks(chunk):
            product = haar2d(np.prod([ihaar2d(_largest(haar2d(f.reshape(-1, n, n)).reshape(-1, n2), self.k)
                                              .reshape(-1, n, n)) for f in self._functions(a, b)], axis=0)).reshape(-1, n2)
            mag = np.abs(product)
            keep = mag > 1e-9 * np.maximum(mag.max(axis=1, keepdims=True), 1e-300)  # structural zeros out
            count = keep.sum(axis=1)
            order = np.argsort(~keep, axis=1, kind="stable")[:, :max(1, int(count.max(initial=0)))]  # nonzeros first
            values = np.take_along_axis(product, order, axis=1) * np.take_along_axis(keep, order, axis=1)
            parts.append((order.astype(np.int32), (values * self.omega).astype(np.float32), count))
            width = max(width, order.shape[1])
        index = np.zeros((bake.n_texels, width), np.int32)
        value = np.zeros((bake.n_texels, width), np.float32)
        self.terms = np.zeros(bake.n_texels, np.int64)  # each texel's nonzero product coefficients
        for (a, b), (order, values, count) in zip(self._chunks(chunk), parts):
            index[a:b, :order.shape[1]], value[a:b, :order.shape[1]], self.terms[a:b] = order, values, count
        self.sparse = linalg.SparseRows(value, index)  # texels with no terms (seen from behind) skipped

    def _functions(self, a: int, b: int) -> tuple:
        """(V, the BRDF slice) of texels a..b, each (b - a, N^2) float64."""
        glossy = getattr(self.bake, "glossy", None)  # a GlossyTransport's shader
        n2 = self.n * self.n
        if glossy is None:
            v = np.unpackbits(self.bake.visibility_bits[a:b], axis=1, count=n2)
            cos = np.asarray(self.bake.normal[a:b], np.float64) @ sphere.texel_directions(self.n).T.astype(np.float64)
            return v.astype(np.float64), np.maximum(cos, 0.0) / np.pi
        from .glossy import ggx_slice_cos

        idx = glossy.active[a:b]
        v = np.unpackbits(glossy.bake.visibility_bits[idx], axis=1, count=n2)
        rho = ggx_slice_cos(glossy.dirs, glossy.bake.normal[idx], glossy.views[a:b], glossy.roughness[idx])
        return v.astype(np.float64), rho.astype(np.float64)

    def _relight(self, light):
        light = self._check(light)
        lc = haar2d(light.T.reshape(3, self.n, self.n)).reshape(3, -1).T.astype(np.float32)  # (N^2, 3)
        return linalg.tinted(self.bake.albedo, self.sparse.dot(lc))


def _largest(h: np.ndarray, k: int) -> np.ndarray:
    """h with all but each row's k largest magnitudes set to 0."""
    if k >= h.shape[1]:
        return h
    out = np.zeros_like(h)
    top = np.argpartition(-np.abs(h), k - 1, axis=1)[:, :k]
    np.put_along_axis(out, top, np.take_along_axis(h, top, axis=1), axis=1)
    return out


METHODS = {"SH": SHShader, "PCA": PCAShader, "HAAR": HaarShader, "HAAR_TPI": HaarTPIShader, "SG": SGShader}


def make_shader(method: str, bake: BakeResult, floats: int = 192):
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}: one of REFERENCE, {', '.join(METHODS)}")
    return METHODS[method](bake, floats)
