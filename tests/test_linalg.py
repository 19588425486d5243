"""The relight's products: the blocked forms give what the plain products give."""
import numpy as np
import pytest

from nbf_addon import linalg


@pytest.mark.parametrize("rows, k, columns", [(40000, 320, 3), (5000, 1024, 1), (3001, 700, 4), (10, 320, 3), (9000, 200, 6)])
def test_tall_skinny_matches_matmul(rows, k, columns):
    rng = np.random.default_rng(rows)
    a = rng.standard_normal((rows, k)).astype(np.float32)
    b = rng.standard_normal((k, columns)).astype(np.float32)
    got = linalg.tall_skinny(a, b)
    want = a.astype(np.float64) @ b
    assert got.shape == (rows, columns) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4 * np.sqrt(k))


def test_tall_skinny_takes_views_and_other_dtypes():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((1000, 2000)).astype(np.float32)
    b = rng.standard_normal((1000, 3))
    view = a.T  # not C-contiguous: the plain product
    np.testing.assert_allclose(linalg.tall_skinny(view, b), view @ b, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(linalg.tall_skinny(a[:, :1000].copy(), b), a[:, :1000] @ b, rtol=1e-4, atol=1e-3)


def test_tinted_is_the_product_in_either_layout():
    rng = np.random.default_rng(3)
    albedo = rng.random((500, 3)).astype(np.float32)
    for radiance in (rng.random((500, 3)).astype(np.float32), np.ascontiguousarray(rng.random((3, 500)), np.float32).T):
        got = linalg.tinted(albedo, radiance)
        assert got.shape == (500, 3) and got.dtype == np.float32 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, albedo * radiance)
    for other in (np.float32(0.5), np.array([0.2, 0.5, 0.9], np.float32)):  # one albedo for every texel
        np.testing.assert_array_equal(linalg.tinted(other, radiance), other * radiance)


def test_gather_dot_matches_einsum():
    rng = np.random.default_rng(2)
    table = rng.standard_normal((4096, 3)).astype(np.float32)
    index = rng.integers(0, 4096, (2500, 96))
    values = rng.standard_normal((2500, 96)).astype(np.float32)
    got = linalg.gather_dot(values, index, table, step=1000)  # a last, shorter block
    want = np.einsum("tk,tkc->tc", values.astype(np.float64), table[index])
    assert got.shape == (2500, 3)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4 * np.sqrt(96))
    wide = rng.standard_normal((4096, 5)).astype(np.float32)  # more than 4 columns: rows gathered as they are
    np.testing.assert_allclose(linalg.gather_dot(values, index, wide), np.einsum("tk,tkc->tc", values, wide[index]),
                               rtol=0, atol=1e-4 * np.sqrt(96))


def test_gather_dot_shared_among_cores_gives_the_same_sums(monkeypatch):
    rng = np.random.default_rng(12)
    table = rng.standard_normal((1024, 3)).astype(np.float32)
    index = rng.integers(0, 1024, (700, 40))
    values = rng.standard_normal((700, 40)).astype(np.float32)
    monkeypatch.setattr(linalg, "GATHER_SHARED", 1 << 40)  # one part, on the caller
    alone = linalg.gather_dot(values, index, table, step=64)
    monkeypatch.setattr(linalg, "GATHER_SHARED", 1)
    monkeypatch.setattr(linalg, "cores", lambda: 3)  # three parts of whole blocks, two on helpers
    calls = []
    real = linalg.beside
    monkeypatch.setattr(linalg, "beside", lambda fn, *args: calls.append(args[:2]) or real(fn, *args))
    shared = linalg.gather_dot(values, index, table, step=64)
    assert calls == [(192, 448), (448, 700)]  # 11 blocks of 64 rows: 3, 4 and 4 of them
    np.testing.assert_array_equal(shared, alone)
    assert linalg.gather_dot(values[:0], index[:0], table).shape == (0, 3)


def test_sparse_rows_skip_rows_of_zeros_and_shade_them_zero():
    rng = np.random.default_rng(3)
    table = rng.standard_normal((512, 3)).astype(np.float32)
    index = rng.integers(0, 512, (300, 16))
    values = rng.standard_normal((300, 16)).astype(np.float32)
    values[::3] = 0.0  # a third of the rows: texels seen from behind
    sparse = linalg.SparseRows(values, index)
    assert np.array_equal(sparse.rows, np.nonzero(np.arange(300) % 3)[0]) and len(sparse.values) == 200
    got = sparse.dot(table)
    assert got.shape == (300, 3) and not got[::3].any()
    np.testing.assert_allclose(got, np.einsum("tk,tkc->tc", values, table[index]), rtol=0, atol=1e-4 * 4)
    assert linalg.SparseRows(values[1:3], index[1:3]).rows is None  # no row of zeros: every row, not copied


def test_dense_rows_skip_rows_of_zeros_and_give_the_full_product(monkeypatch):
    monkeypatch.setattr(linalg, "QUANTISE_BYTES", 0)  # 16-bit codes at any size
    rng = np.random.default_rng(4)
    coeffs = rng.standard_normal((3000, 64)).astype(np.float32)
    coeffs[7] *= 1e-4  # a dim row keeps its own precision
    coeffs[1::2] = 0.0  # half the rows: texels seen from behind
    b = rng.standard_normal((64, 3)).astype(np.float32)
    dense = linalg.DenseRows(coeffs)
    assert dense.codes.shape == (1500, 64) and dense.codes.dtype == np.int16
    # within half a code step (and float32's rounding of the scaled value, 1/256 of a step at most):
    # a step is 1/32767 of the row's largest
    step = np.abs(coeffs).max(axis=1, keepdims=True) / linalg.STEPS
    err = np.abs(dense.full() - coeffs)
    assert (err <= (0.5 + 1 / 256) * step).all() and (err > 0.4 * step).any()
    assert not dense.full()[1::2].any()
    picked = np.array([7, 8, 2999, 0, 7])
    assert np.array_equal(dense.take(picked), dense.full()[picked])
    got = dense.dot(b)
    assert got.shape == (3000, 3) and not got[1::2].any()
    np.testing.assert_allclose(got, dense.full() @ b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[7], coeffs[7] @ b, rtol=1e-3)  # the dim row
    every = linalg.DenseRows(coeffs[::2])  # no row of zeros: every row is kept
    assert every.rows is None and np.array_equal(every.full(), dense.full()[::2])
    assert np.array_equal(every.take(picked[:3] // 2), dense.full()[::2][picked[:3] // 2])
    few = coeffs[:8].copy()  # one row of zeros in eight: below SKIP_SHARE, every row is multiplied
    few[1::2] = 1.0
    few[3] = 0.0
    assert linalg.DenseRows(few).rows is None and not linalg.DenseRows(few).dot(b)[3].any()
    # small terms stay float32, exactly
    monkeypatch.setattr(linalg, "QUANTISE_BYTES", coeffs.nbytes)
    small = linalg.DenseRows(coeffs)
    assert not small.quantised and np.array_equal(small.full(), coeffs)
    assert np.array_equal(small.take(picked), coeffs[picked])
    np.testing.assert_allclose(small.dot(b), coeffs @ b, rtol=1e-5, atol=1e-4)
    basis_t = rng.standard_normal((64, 500)).astype(np.float32)
    light = rng.random((500, 3)).astype(np.float32)
    for rows in (small, dense):  # tall_skinny, or unthreaded before a quantised relight
        np.testing.assert_allclose(rows.project(basis_t, light), basis_t @ light, rtol=1e-4, atol=1e-3)


def test_unthreaded_products_are_the_product():
    rng = np.random.default_rng(6)
    for m, k in ((5, 7), (320, 4096), (3000, 640)):
        a = rng.standard_normal((m, k)).astype(np.float32)
        b = rng.standard_normal((k, 3)).astype(np.float32)
        np.testing.assert_allclose(linalg.unthreaded(a, b), a @ b, rtol=1e-4, atol=1e-3)


def test_dense_rows_share_the_product_with_the_helper_and_work_without_it(monkeypatch):
    """A product of many rows runs half on the helper thread: the same result alone, from two
    threads at once, and where the helper was stopped under it (the extension unregistering)."""
    import concurrent.futures

    monkeypatch.setattr(linalg, "QUANTISE_BYTES", 0)
    rng = np.random.default_rng(5)
    coeffs = rng.standard_normal((4 * linalg.BLOCK_ROWS[1] + 37, 40)).astype(np.float32)
    dense = linalg.DenseRows(coeffs)
    assert dense.quantised
    lights = [rng.standard_normal((40, 3)).astype(np.float32) for _ in range(6)]
    linalg.stop_helper()
    alone = []
    for b in lights:
        stopped = linalg.helper()
        stopped.shutdown(wait=True)  # every block on the calling thread
        alone.append(dense.dot(b))
        linalg.stop_helper()
        np.testing.assert_allclose(alone[-1], dense.full() @ b, rtol=1e-5, atol=1e-4)
    threads = None
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        for _ in range(3):
            for got, want in zip(pool.map(dense.dot, lights), alone):
                np.testing.assert_array_equal(got, want)
            threads = threads or list(linalg.helper()._threads)
    assert threads and all(t.is_alive() for t in threads)
    # a relight on a helper thread runs all its blocks there instead of waiting for a queue it
    # may be the one to serve (one helper on two cores: it would wait for itself)
    on_helper = linalg.helper().submit(dense.dot, lights[0])
    np.testing.assert_array_equal(on_helper.result(timeout=60), alone[0])
    linalg.stop_helper()
    assert not any(t.is_alive() for t in threads) and linalg.helper.cache_info().currsize == 0
    linalg.stop_helper()  # twice is harmless


@pytest.mark.parametrize("rows, count", [(1, 8), (37, 64), (1000, 1024), (4103, 4096)])
def test_transpose_bits_is_packbits_of_the_transpose(rows, count):
    v = np.random.default_rng(rows).integers(0, 2, (rows, count), dtype=np.uint8)
    got = linalg.transpose_bits(np.packbits(v, axis=1), count)
    assert got.shape == (count, -(-rows // 8)) and got.dtype == np.uint8
    assert np.array_equal(got, np.packbits(v.T, axis=1))
    with pytest.raises(ValueError):
        linalg.transpose_bits(np.packbits(v, axis=1), count + 8)
