"""The relight's products, the plain numpy forms against nbf_addon.linalg's (medians of 40).

    .venv/bin/python benchmarks/products.py [--dense | --top | --gather]

- (texels x K) @ (K x 3), the linear methods' relight: `a @ b` against linalg.tall_skinny;
- with --dense, only this: linalg.DenseRows' relight in 16-bit fixed point against float32
  (tall_skinny), at sizes around its QUANTISE_BYTES threshold, run 10 times in a row each in turn
  (after a float32 relight a BLAS thread spins for about 10 ms, which would slow the first fixed
  point relight after it; see benchmarks/interleaved.py);
- with --top, only this: the glossy lobe cores' selection, each texel's 32 largest of 256
  candidates over 65536 texels, np.argpartition against glossy._largest (medians of 10);
- with --gather, only this: linalg.gather_dot as it was before its blocks were sized to the
  terms and shared among the cores (blocks of 1024 texels on the calling thread) against now, at
  the shapes of NEURAL's lobe cores (32 terms) and of Haar as a triple product on the glossy
  sphere (640 terms), at 64^2 and 256^2 texels (1747 and 28000 facing), random indices into a
  64^2-direction light; the two alternate, 3 rounds of medians of 20;
- the sparse relights (Haar's kept coefficients, SG's lobes): an einsum over the gathered rows
  against linalg.gather_dot;
- for scale, the float32 throughput of the plain product of a camera move's projection on U,
  (65536 x 1024) @ (1024 x 192).
"""
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from nbf_addon import linalg  # noqa: E402


def median_ms(fn, repeat=40):
    fn()
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def dense(rng) -> None:
    import statistics

    for rows, k in ((16384, 320), (32768, 320), (49152, 320), (65536, 192), (65536, 320)):
        a = rng.standard_normal((rows, k)).astype(np.float32)
        b = rng.standard_normal((k, 3)).astype(np.float32)
        shapes = {}
        for name, limit in (("float32", 1 << 62), ("int16", 0)):
            linalg.QUANTISE_BYTES = limit
            shapes[name] = linalg.DenseRows(a)
        times = {name: [] for name in shapes}
        for i in range(16):
            for name in (("float32", "int16") if i % 2 else ("int16", "float32")):
                for _ in range(10):
                    t = time.perf_counter()
                    shapes[name].dot(b)
                    times[name].append(time.perf_counter() - t)
        f, q = (1e3 * statistics.median(times[name]) for name in ("float32", "int16"))
        print(f"DenseRows ({rows} x {k}, {a.nbytes / 2**20:.0f} MB in float32) @ ({k} x 3): float32 {f:.2f} ms, "
              f"int16 {q:.2f} ms")


def top(rng) -> None:
    from nbf_addon import glossy

    rho = rng.random((65536, 256)).astype(np.float32)
    plain = median_ms(lambda: np.argpartition(-rho, 31, axis=1)[:, :32], repeat=10)
    packed = median_ms(lambda: glossy._largest(rho, 32), repeat=10)
    print(f"the 32 largest of 256 over 65536 rows: argpartition {plain:.0f} ms, glossy._largest {packed:.0f} ms")


def gather(rng) -> None:
    table = rng.random((4096, 3)).astype(np.float32)
    shared = linalg.GATHER_SHARED
    for texels, kept in ((1747, 32), (28000, 32), (1747, 640), (28000, 640)):
        values = rng.random((texels, kept)).astype(np.float32)
        index = rng.integers(0, 4096, (texels, kept)).astype(np.int32)
        times = {"before": [], "now": []}
        for i in range(3):
            for name in (("before", "now") if i % 2 == 0 else ("now", "before")):
                linalg.GATHER_SHARED = (1 << 62) if name == "before" else shared
                step = 1024 if name == "before" else None
                times[name].append(median_ms(lambda: linalg.gather_dot(values, index, table, step=step), repeat=20))
        linalg.GATHER_SHARED = shared
        before, now = (float(np.median(times[k])) for k in ("before", "now"))
        print(f"gather_dot ({texels} texels x {kept}): before {before:.2f} ms, now {now:.2f} ms ({before / now:.1f}x)")


def main() -> int:
    rng = np.random.default_rng(0)
    if "--gather" in sys.argv[1:]:
        gather(rng)
        return 0
    if "--dense" in sys.argv[1:]:
        dense(rng)
        return 0
    if "--top" in sys.argv[1:]:
        top(rng)
        return 0
    for rows, k in ((65536, 320), (65536, 1024), (4096, 320)):
        a = rng.standard_normal((rows, k)).astype(np.float32)
        b = rng.standard_normal((k, 3)).astype(np.float32)
        plain, blocked = median_ms(lambda: a @ b), median_ms(lambda: linalg.tall_skinny(a, b))
        print(f"({rows} x {k}) @ ({k} x 3): a @ b {plain:.2f} ms, tall_skinny {blocked:.2f} ms ({plain / blocked:.1f}x)")
    for name, texels, kept in (("Haar-192", 4096, 96), ("SG-192", 4096, 48)):
        index = rng.integers(0, 4096, (texels, kept)).astype(np.int32)
        values = rng.standard_normal((texels, kept)).astype(np.float32)
        table = rng.standard_normal((4096, 3)).astype(np.float32)
        plain = median_ms(lambda: np.einsum("tk,tkc->tc", values, table[index]))
        gathered = median_ms(lambda: linalg.gather_dot(values, index, table))
        print(f"{name} ({texels} texels x {kept}): einsum {plain:.2f} ms, gather_dot {gathered:.2f} ms "
              f"({plain / gathered:.1f}x)")
    rows = rng.standard_normal((65536, 1024)).astype(np.float32)
    basis = rng.standard_normal((1024, 192)).astype(np.float32)
    ms = median_ms(lambda: rows @ basis, repeat=5)
    print(f"(65536 x 1024) @ (1024 x 192): {ms:.0f} ms, {2 * 65536 * 1024 * 192 / ms / 1e6:.0f} GFLOP/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
