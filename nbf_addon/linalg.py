"""The relight's one heavy product, (texels x K) @ (K x 3), made fast.

A relight multiplies a tall per-texel matrix (65536 x 320 at 256^2 texels) by a light code of a
few columns (RGB). OpenBLAS's sgemm handles so few columns poorly: on this project's 2-core Xeon
it ran at about half the speed of three matrix-vector products (one per column). Three
matrix-vector products over the whole matrix read it three times, though. `tall_skinny` walks
the matrix in blocks of about 1.5 MB, which stay in a core's L2 cache, and runs the column
products on each block, so the matrix is read from memory once. benchmarks/products.py times
both forms: 65536 x 320 in 4.9 ms against 9.8 ms for `a @ b`, 65536 x 1024 in 18.8 ms against
31.7 ms (2026-12-13).

The per-texel terms of the cached relights (NEURAL's, PCA's, SH's) go through `DenseRows`, which
keeps large ones in 16-bit fixed point and shares their product among the cores (below).
"""
from __future__ import annotations

import concurrent.futures
import functools
import os
import threading

import numpy as np

BLOCK_BYTES = 3 << 19  # 1.5 MiB of rows a block
MAX_COLUMNS = 4  # beyond this a blocked sgemm does as well


def cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


_ON_HELPER = threading.local()


def _mark_helper() -> None:
    _ON_HELPER.yes = True


@functools.lru_cache(maxsize=1)
def helper() -> concurrent.futures.ThreadPoolExecutor:
    """The threads beside the caller's, one a core but the caller's, started as they are first
    needed: the sun's splat runs on one while R rotates the light (lightcode.LightCode.rotated), and
    a large DenseRows relight shares its rows among them."""
    return concurrent.futures.ThreadPoolExecutor(max(1, cores() - 1), thread_name_prefix="nbf-helper",
                                                 initializer=_mark_helper)


def stop_helper() -> None:
    """Shut the helper threads down, if any were started (the extension's unregister does); the
    next use starts them again."""
    if helper.cache_info().currsize:
        helper().shutdown(wait=True)
        helper.cache_clear()


def beside(fn, *args):
    """fn(*args) submitted to the helper threads: a future, or None where the caller runs fn
    itself: the helpers were stopped meanwhile (another thread unregistering the extension), or
    the caller is a helper, which must not wait for a queue it may be the one to serve."""
    if getattr(_ON_HELPER, "yes", False):
        return None
    try:
        return helper().submit(fn, *args)
    except RuntimeError:
        return None


def shared(part, bounds: list, *args) -> None:
    """part(start, stop, *args) for each consecutive pair of `bounds`: the first range on the
    calling thread, the others on the helper threads (`beside`; on the caller where it declines),
    returning once all are done."""
    pending = [(a, z, beside(part, a, z, *args)) for a, z in zip(bounds[1:-1], bounds[2:])]
    part(bounds[0], bounds[1], *args)
    for a, z, done in pending:
        if done is None:  # the helpers were stopped meanwhile, or the caller is one
            part(a, z, *args)
        else:
            done.result()


def tall_skinny(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for a (m, k) float32 matrix and b (k, c) with c <= MAX_COLUMNS; (m, c) float32.

    Other shapes, a matrix `a` that is not C-ordered float32, and small products fall back to
    a @ b; `b` is used in float32. The result is a transposed view of a (c, m) array, which
    numpy's elementwise operations accept as they would a C-ordered one."""
    if (a.ndim != 2 or b.ndim != 2 or b.shape[1] > MAX_COLUMNS or a.dtype != np.float32
            or not a.flags.c_contiguous or a.shape[0] * a.shape[1] * 4 < 2 * BLOCK_BYTES):
        return a @ b
    m, k = a.shape
    columns = np.ascontiguousarray(b.T, np.float32)  # (c, k)
    out = np.empty((columns.shape[0], m), np.float32)
    step = max(64, BLOCK_BYTES // (4 * k))
    for start in range(0, m, step):
        stop = min(m, start + step)
        block = a[start:stop]
        for c, column in enumerate(columns):
            np.matmul(block, column, out=out[c, start:stop])
    return out.T


def tinted(albedo: np.ndarray, radiance: np.ndarray) -> np.ndarray:
    """albedo * radiance for (m, 3) arrays, as a C-ordered array. Where `radiance` is a product's
    transposed view (tall_skinny, DenseRows.scatter), the product runs along the (3, m) array it
    views and is written through the result's transpose: numpy multiplies arrays of mixed layouts
    a row of 3 at a time, several times slower."""
    albedo = np.asarray(albedo)
    if albedo.ndim == 2 and radiance.ndim == 2 and not radiance.flags.c_contiguous and radiance.T.flags.c_contiguous:
        out = np.empty(np.broadcast_shapes(albedo.shape, radiance.shape), np.result_type(albedo, radiance))
        np.multiply(radiance.T, albedo.T, out=out.T)
        return out
    return albedo * radiance


def gather_dot(values: np.ndarray, index: np.ndarray, table: np.ndarray, step: int | None = None) -> np.ndarray:
    """out[t] = sum_k values[t, k] * table[index[t, k]], the relight of the sparse bases (Haar's kept
    coefficients, SG's lobes, NEURAL's lobe cores): (t, k), (t, k) ints, valid indices of table
    (a table of up to 4 columns does not check them), (D, c) -> (t, c) float32.

    Each block of texels gathers its (step, k, c) rows and contracts them in one batched product:
    6.7x faster than an einsum over the gathered rows at 4096 texels x 96 coefficients
    (benchmarks/products.py, before the packing below). A table of up to 4 columns is padded to 4
    floats a row and gathered as one 16-byte element (complex128), (step, k, 4) a block, several
    times faster than gathering rows of 3 floats. A block holds at most about BLOCK_BYTES of
    gathered rows (`step` texels, 64 to 1024: 1024 for NEURAL's 32-direction cores, 512 KB; about
    150 for Haar's 640 terms), so it stays in a core's L2 cache. The blocks are shared among the
    cores (`shared`: numpy's take and matmul run outside the GIL), as a DenseRows relight shares
    its rows, in parts of at least GATHER_SHARED entries."""
    values = np.asarray(values, np.float32)
    table = np.asarray(table, np.float32)
    c = table.shape[1]
    packed = None
    if c <= 4:
        padded = np.zeros((len(table), 4), np.float32)
        padded[:, :c] = table
        packed = padded.view(np.complex128)[:, 0]
    m = values.shape[0]
    out = np.empty((m, 1, 4 if packed is not None else c), np.float32)
    if step is None:
        step = int(np.clip(BLOCK_BYTES // (out.shape[2] * 4 * max(1, values.shape[1])), 64, 1024))
    blocks = -(-m // step)
    parts = max(1, min(cores(), blocks, values.size // GATHER_SHARED))
    shared(_gather_part, [blocks * i // parts * step for i in range(parts)] + [m], values, index,
           table, packed, out, step)
    return out[:, 0, :c]


# the fewest entries (texels x terms) in each of gather_dot's parts when it shares its blocks among
# the cores: below it a helper's start and wait cost more than they save
GATHER_SHARED = 1 << 15


def _gather_part(start: int, stop: int, values, index, table, packed, out, step: int) -> None:
    """gather_dot's rows start..stop, into out[start:stop]."""
    for a in range(start, stop, step):
        b = min(stop, a + step)
        if packed is None:
            rows = np.take(table, index[a:b], axis=0)
        else:  # "clip": the indices are valid, and take skips its bounds check
            rows = packed.take(index[a:b], mode="clip").view(np.float32).reshape(b - a, -1, 4)
        np.matmul(values[a:b, None, :], rows, out=out[a:b])


# the row-skipping relights skip rows of zeros only where they are at least this share of the rows:
# putting the results back among zeros costs about as much as 5% of the rows' products (on the
# 256^2 plane, whose fully shadowed texels are 4.5% of its rows, PCA's relight took 0.6 ms longer
# for skipping them); a closed glossy object has about half its texels seen from behind
SKIP_SHARE = 0.25


def _live_rows(values: np.ndarray):
    """The indices of the rows that are not all 0, or None (every row) when fewer than SKIP_SHARE
    of the rows are all 0."""
    live = np.any(values != 0, axis=1)
    return None if np.count_nonzero(~live) < SKIP_SHARE * len(live) else np.nonzero(live)[0]


class _Rows:
    """What the row-skipping relights share: `rows`, the rows kept (None: every row), and their
    results put back among the others' zeros."""

    rows: np.ndarray | None
    n_rows: int

    def scatter(self, part: np.ndarray) -> np.ndarray:
        """The kept rows' results (len(rows), c) -> (n_rows, c), 0 elsewhere; as `tall_skinny`
        returns its products, the transposed view of a (c, n_rows) array."""
        if self.rows is None:
            return part
        out = np.zeros((part.shape[1], self.n_rows), np.float32).T
        out[self.rows] = part
        return out


class SparseRows(_Rows):
    """A sparse relight, out[t] = sum_k values[t, k] * table[index[t, k]] (`gather_dot`), that
    skips the rows whose values are all 0 where they are many (`SKIP_SHARE`): glossy texels seen
    from behind, whose functions are 0. They shade 0 and gather nothing. `rows` lists the others
    (None: every row), and `values` and `index` hold theirs only."""

    def __init__(self, values: np.ndarray, index: np.ndarray):
        self.n_rows = len(values)
        self.rows = _live_rows(values)
        self.values = values if self.rows is None else np.ascontiguousarray(values[self.rows])
        self.index = index if self.rows is None else np.ascontiguousarray(index[self.rows])

    def dot(self, table: np.ndarray) -> np.ndarray:
        """(n_rows, c) float32."""
        return self.scatter(gather_dot(self.values, self.index, table))


# numpy's OpenBLAS runs a float32 product (m, k) @ (k, c) on its own threads above about 10^6
# multiply-adds (983040 stayed on the calling thread, 1474560 did not), and every sgemv on them;
# after such a product one of its threads spins for about 10 ms, holding the core that DenseRows'
# helper thread would use. `unthreaded` cuts a product under this many multiply-adds a call.
UNTHREADED_MACS = 3 << 18


def unthreaded(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for (m, k) and (k, c) float32, in row blocks that OpenBLAS runs on the calling thread
    (UNTHREADED_MACS): a light's projection before a DenseRows relight leaves no BLAS thread
    spinning."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    rows = max(1, UNTHREADED_MACS // max(1, a.shape[1] * b.shape[1]))
    if rows >= len(a):
        return a @ b
    out = np.empty((len(a), b.shape[1]), np.float32)
    for start in range(0, len(a), rows):
        np.matmul(a[start:start + rows], b, out=out[start:start + rows])
    return out


# Where its float32 terms would not fit in the L3 cache (32 MB on the 2-core AMD EPYC this was
# measured on), DenseRows keeps them as 16-bit integers: each row divided by its largest magnitude
# and rounded to one of +-STEPS. An entry is then within half a step (plus float32's rounding of
# the scaled value, 1/256 of a step at most), a step being 1/STEPS of its row's largest. A relight
# reads half the bytes; below the threshold float32 read from the cache is as fast
# (benchmarks/products.py --dense; docs/benchmarks.md, *Live rotation*).
STEPS = 32767
QUANTISE_BYTES = 32 << 20
BLOCK_ROWS = (64, 2048)  # the fewest and most int16 rows converted to float32 at a time


class DenseRows(_Rows):
    """A dense relight, out = coeffs @ b, that skips the rows of coeffs that are all 0 (glossy
    texels seen from behind) as SparseRows does; `codes` holds the other rows only, in 16-bit fixed
    point (above) where they are large, else as they are (float32).

    A large relight is memory bound (NEURAL's 320 floats a texel at 256^2 texels are 84 MB in
    float32), so it reads int16 codes and converts each block of rows to float32 in the L2 cache
    before its product. The blocks are shared between the calling thread and the helper thread
    (both convert and multiply outside the GIL), and each block's product stays under
    UNTHREADED_MACS, so BLAS threads take no core from them."""

    def __init__(self, coeffs: np.ndarray, chunk: int = 1024):
        coeffs = np.asarray(coeffs, np.float32)
        self.n_rows, self.width = coeffs.shape
        self.rows = _live_rows(coeffs)
        live = coeffs if self.rows is None else coeffs[self.rows]
        self._where = None
        self.step = np.ones(len(live), np.float32)  # a row's value of one code step
        if live.nbytes <= QUANTISE_BYTES:
            self.codes = live
            return
        # a camera move builds these again for its glossy texels: no temporary as large as the
        # terms, and each chunk's passes in the L2 cache (about 30 ms more than float32 at 65536 x 320)
        self.codes = np.empty(live.shape, np.int16)
        with np.errstate(invalid="ignore"):  # NaN terms give NaN steps, so their relights are NaN
            for a in range(0, len(live), chunk):
                b = min(len(live), a + chunk)
                part = live[a:b]
                peak = np.maximum(part.max(axis=1), -part.min(axis=1))
                scaled = part * (STEPS / np.where(peak > 0, peak, 1.0))[:, None].astype(np.float32)
                np.rint(scaled, out=scaled)
                np.copyto(self.codes[a:b], scaled, casting="unsafe")
                self.step[a:b] = peak / STEPS

    @property
    def quantised(self) -> bool:
        return self.codes.dtype == np.int16

    def _decode(self, codes: np.ndarray, step: np.ndarray) -> np.ndarray:
        return codes * step[:, None] if self.quantised else codes

    @property
    def values(self) -> np.ndarray:
        """The kept rows' coefficients as the relight sees them, (len(codes), k) float32."""
        return self._decode(self.codes, self.step) if self.quantised else self.codes

    def take(self, index: np.ndarray) -> np.ndarray:
        """The coefficients of rows `index` (of all n_rows) as the relight sees them, (len(index), k)
        float32; skipped rows 0."""
        if self.rows is None:
            return self._decode(self.codes[index], self.step[index])
        if self._where is None:  # each row's place among the kept ones, the skipped at a zero row
            where = np.full(self.n_rows, len(self.codes), np.intp)
            where[self.rows] = np.arange(len(self.codes))
            self._where = where
        at = self._where[index]
        kept = at < len(self.codes)
        out = np.zeros((len(at), self.width), np.float32)
        out[kept] = self._decode(self.codes[at[kept]], self.step[at[kept]])
        return out

    def full(self) -> np.ndarray:
        """The coefficients of every row as the relight sees them, (n_rows, k); skipped rows 0."""
        if self.rows is None:
            return self.values
        out = np.zeros((self.n_rows, self.width), np.float32)
        out[self.rows] = self.values
        return out

    def _part(self, start: int, stop: int, b: np.ndarray, out: np.ndarray, step: int) -> None:
        block = np.empty((min(step, stop - start), self.width), np.float32)
        for a in range(start, stop, step):
            z = min(stop, a + step)
            rows = block[:z - a]
            np.copyto(rows, self.codes[a:z], casting="unsafe")
            np.matmul(rows, b, out=out[a:z])
        out[start:stop] *= self.step[start:stop, None]

    def project(self, basis_t: np.ndarray, light: np.ndarray) -> np.ndarray:
        """basis_t @ light, the light's code for this relight: `unthreaded` before a quantised
        relight, whose helpers a spinning BLAS thread would slow, else `tall_skinny` (its BLAS
        threads are faster on a wide basis, such as SH's at 64^2 directions)."""
        return (unthreaded if self.quantised else tall_skinny)(basis_t, light)

    def dot(self, b: np.ndarray) -> np.ndarray:
        """(n_rows, c) float32."""
        if not self.quantised:
            return self.scatter(tall_skinny(self.codes, b))
        b = np.ascontiguousarray(b, np.float32)  # (k, c)
        step = int(np.clip(UNTHREADED_MACS // (self.width * b.shape[1]), *BLOCK_ROWS))
        m = len(self.codes)
        out = np.empty((m, b.shape[1]), np.float32)
        # a part a core, each a whole number of blocks: the first here, the others on the helpers
        parts = max(1, min(cores(), m // step))
        shared(self._part, [m * i // parts // step * step for i in range(parts)] + [m], b, out, step)
        return self.scatter(out)


_BIT_REVERSED = np.array([int(f"{i:08b}"[::-1], 2) for i in range(256)], np.uint8)


def transpose_bits(bits: np.ndarray, count: int) -> np.ndarray:
    """The transpose of a bit matrix packed along its rows (np.packbits(v, axis=1) of an (m, count)
    v): np.packbits(v.T, axis=1), (count, ceil(m / 8)) uint8, without unpacking it. Each 8 x 8
    block of bits, read as one 64-bit word, is transposed by three masked swaps (Hacker's Delight,
    7-3), a few times faster than unpacking, transposing and packing again."""
    m, width = bits.shape
    if width * 8 < count:
        raise ValueError(f"{width} bytes a row hold {width * 8} bits, not {count}")
    padded = -(-m // 8) * 8
    if padded != m:
        bits = np.concatenate([bits, np.zeros((padded - m, width), np.uint8)])
    # word (i, j): the bytes of rows 8i..8i+7 in column byte j, row r in byte r
    x = np.ascontiguousarray(bits.reshape(padded // 8, 8, width).transpose(0, 2, 1)).view(np.uint64)[..., 0]
    u = np.uint64
    for shift, mask in ((7, 0x00AA00AA00AA00AA), (14, 0x0000CCCC0000CCCC), (28, 0x00000000F0F0F0F0)):
        t = (x ^ (x >> u(shift))) & u(mask)
        x = x ^ t ^ (t << u(shift))
    # byte c of a word now holds column 8j + 7 - c, its rows from the least significant bit: reverse
    # both orders to packbits' (first column first, first row in the most significant bit)
    y = x.view(np.uint8).reshape(padded // 8, width, 8)[:, :, ::-1]
    planes = _BIT_REVERSED[np.ascontiguousarray(y.transpose(1, 2, 0)).reshape(width * 8, padded // 8)]
    return planes[:count]
