"""The relight's one heavy product, (texels x K) @ (K x 3), made fast.

A relight multiplies a tall per-texel matrix (65536 x 320 at 256^2 texels) by a light code of a
few columns (RGB). OpenBLAS's sgemm handles so few columns poorly: on this project's 2-core Xeon
it ran at about half the speed of three matrix-vector products (one per column). Three
matrix-vector products over the whole matrix read it three times, though. `tall_skinny` walks
the matrix in blocks of about 1.5 MB, which stay in a core's L2 cache, and runs the column
products on each block, so the matrix is read from memory once. benchmarks/products.py times
both forms: 65536 x 320 in 4.9 ms against 9.8 ms for `a @ b`, 65536 x 1024 in 18.8 ms against
31.7 ms (2026-12-13).
"""
from __future__ import annotations

import numpy as np

BLOCK_BYTES = 3 << 19  # 1.5 MiB of rows a block
MAX_COLUMNS = 4  # beyond this a blocked sgemm does as well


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


def gather_dot(values: np.ndarray, index: np.ndarray, table: np.ndarray, step: int = 1024) -> np.ndarray:
    """out[t] = sum_k values[t, k] * table[index[t, k]], the relight of the sparse bases (Haar's kept
    coefficients, SG's lobes, NEURAL's lobe cores): (t, k), (t, k) ints, valid indices of table
    (a table of up to 4 columns does not check them), (D, c) -> (t, c) float32.

    Each block of texels gathers its (step, k, c) rows and contracts them in one batched product:
    6.7x faster than an einsum over the gathered rows at 4096 texels x 96 coefficients
    (benchmarks/products.py, before the packing below). A table of up to 4 columns is padded to 4
    floats a row and gathered as one 16-byte element (complex128), (step, k, 4) a block, several
    times faster than gathering rows of 3 floats."""
    values = np.asarray(values, np.float32)
    table = np.asarray(table, np.float32)
    c = table.shape[1]
    packed = None
    if c <= 4:
        padded = np.zeros((len(table), 4), np.float32)
        padded[:, :c] = table
        packed = padded.view(np.complex128)[:, 0]
    out = np.empty((values.shape[0], 1, 4 if packed is not None else c), np.float32)
    for start in range(0, values.shape[0], step):
        stop = min(values.shape[0], start + step)
        if packed is None:
            rows = np.take(table, index[start:stop], axis=0)
        else:  # "clip": the indices are valid, and take skips its bounds check
            rows = packed.take(index[start:stop], mode="clip").view(np.float32).reshape(stop - start, -1, 4)
        np.matmul(values[start:stop, None, :], rows, out=out[start:stop])
    return out[:, 0, :c]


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


class DenseRows(_Rows):
    """A dense relight, out = coeffs @ b (`tall_skinny`), that skips the rows of coeffs that are all
    0 (glossy texels seen from behind) as SparseRows does. `values` holds the other rows only."""

    def __init__(self, coeffs: np.ndarray):
        self.n_rows = len(coeffs)
        self.rows = _live_rows(coeffs)
        self.values = coeffs if self.rows is None else np.ascontiguousarray(coeffs[self.rows])

    def dot(self, b: np.ndarray) -> np.ndarray:
        """(n_rows, c) float32."""
        return self.scatter(tall_skinny(self.values, b))

    def full(self) -> np.ndarray:
        """The coefficients of every row, (n_rows, k), the skipped ones 0."""
        if self.rows is None:
            return self.values
        out = np.zeros((self.n_rows, self.values.shape[1]), self.values.dtype)
        out[self.rows] = self.values
        return out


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
