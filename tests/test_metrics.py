"""Error metrics: zero for identical images, growing with the error."""
import numpy as np

from nbf_addon import metrics


def image(seed=0):
    rng = np.random.default_rng(seed)
    base = np.linspace(0.1, 2.0, 32)[None, :, None] * np.ones((32, 32, 3))
    return (base + 0.05 * rng.random((32, 32, 3))).astype(np.float32)


def test_identical_images_have_zero_error():
    a = image()
    assert metrics.relative_rmse(a, a) == 0.0
    assert abs(metrics.dssim(a, a)) < 1e-9
    assert metrics.flip(a, a) < 1e-6


def test_errors_grow_with_the_perturbation():
    a = image()
    rng = np.random.default_rng(1)
    small = a * (1 + 0.02 * rng.standard_normal(a.shape)).astype(np.float32)
    large = a * (1 + 0.3 * rng.standard_normal(a.shape)).astype(np.float32)
    for metric in (metrics.relative_rmse, metrics.dssim, metrics.flip):
        assert 0 < metric(small.clip(0), a) < metric(large.clip(0), a)
