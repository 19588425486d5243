"""The transport base: procedural receivers, pretraining, and a scene's fit started from it."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("torch")

from nbf_addon import datasets, neural, sphere, transport_base  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = dict(batch=128, hidden=64, features=16)


def test_procedural_receivers_are_shadowed_transport_and_glossy_lobes():
    rng = np.random.default_rng(0)
    rows, lobes = datasets.random_receivers(16, 64, rng)
    assert lobes is None and rows.shape == (64, 256) and rows.min() >= 0
    assert rows.max() <= 1 / np.pi + 1e-6
    # every row is V max(0, n.w)/pi for some normal: it is 0 on at least the lower hemisphere
    assert np.all((rows > 0).mean(axis=1) <= 0.5 + 1e-9)
    assert (rows == 0).mean() > 0.55  # the occluders block some of the upper hemisphere too
    g, lobe = datasets.random_receivers(16, 64, np.random.default_rng(1), glossy=True)
    assert np.all(g <= lobe + 1e-9) and np.all((g == 0) | (g == lobe))  # V rho cos, V in {0, 1}
    # normals all over the sphere, not only +z: the lobes' mean directions spread out
    mean = lobe @ sphere.texel_directions(16)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    assert mean[:, 2].min() < -0.3 and mean[:, 2].max() > 0.3


def test_resample_is_the_area_mean_on_nested_grids_and_keeps_constants():
    rng = np.random.default_rng(2)
    fine = rng.random((32 * 32, 3)).astype(np.float32)
    coarse = transport_base.resample(fine, 32, 16)
    blocks = fine.reshape(16, 2, 16, 2, 3).mean(axis=(1, 3)).reshape(256, 3)
    assert np.allclose(coarse, blocks, atol=1e-6)
    assert np.allclose(transport_base.resample(np.ones((256, 1)), 16, 40), 1.0)
    same = transport_base.resample(fine, 32, 32)
    assert np.array_equal(same, fine) and same is not fine  # a copy: the cached base is never changed


@pytest.fixture(scope="module")
def tiny_base():
    """A small base fitted to procedural diffuse rows at 16^2 directions."""
    src = transport_base.ProceduralRows("diffuse", 16, 1024, seed=0)
    model = neural.fit(src, "diffuse", neural.FitConfig(epochs=15, base=False, **SMALL))
    model.info["latent_rms"] = transport_base.latent_rms(src, model)
    return src, model


def test_a_fit_started_from_its_own_base_starts_where_the_base_ended(tiny_base, monkeypatch):
    src, base = tiny_base
    monkeypatch.setattr(transport_base, "load", lambda kind: base)
    start = neural.fit(src, "diffuse", neural.FitConfig(epochs=0, **SMALL))
    b = start.info["base"]
    assert b["used"] and b["hash"] == base.hash and b["start_drop"] > transport_base.MIN_START_DROP
    # the same rows, so the same PCA: the moved weights decode as the base does (the gain, about 1,
    # and taking the correction off U can only lower the residual)
    ended = np.linalg.norm(src.rows - base.decode(base.latents(src.rows))) / np.linalg.norm(src.rows)
    assert 0.8 < b["gain"] < 1.5
    assert ended * 0.99 < b["start_relative_residual"] <= ended * (1 + 1e-4)
    assert b["start_relative_residual"] < 0.97 * start.info["pca_relative_residual"]


def test_a_base_carries_to_the_same_receivers_at_other_direction_resolutions(monkeypatch):
    # the same seed draws the same receivers at any resolution: the base's maps resampled from
    # 32^2 to 24^2 and 40^2 must decode them as well, with a gain of about 1 (a wrong scale of the
    # resampled basis or maps shows in the gain: (32/24)^2 = 1.78, (32/40)^2 = 0.64)
    src = transport_base.ProceduralRows("diffuse", 32, 1024, seed=0)
    base = neural.fit(src, "diffuse", neural.FitConfig(epochs=15, base=False, **SMALL))
    base.info["latent_rms"] = transport_base.latent_rms(src, base)
    monkeypatch.setattr(transport_base, "load", lambda kind: base)
    monkeypatch.setattr(transport_base, "MIN_START_DROP", 0.0)  # the transfer itself, however small
    for n in (24, 40):
        b = neural.fit(transport_base.ProceduralRows("diffuse", n, 1024, seed=0), "diffuse",
                       neural.FitConfig(epochs=0, **SMALL)).info
        assert 0.8 < b["base"]["gain"] < 1.25
        assert b["base"]["start_relative_residual"] < (1 - 1e-3) * b["pca_relative_residual"]


def test_a_base_never_starts_a_fit_above_pca_and_one_that_barely_helps_is_not_used(tiny_base, monkeypatch):
    _, base = tiny_base
    monkeypatch.setattr(transport_base, "load", lambda kind: base)
    rng = np.random.default_rng(3)
    noise = type("Noise", (), {"direction_res": 16, "n_texels": 512, "rows": rng.random((512, 256)).astype(np.float32),
                               "transport": lambda self, a=0, b=None, dtype=np.float32: self.rows[a:b]})()
    # other receivers (at 24^2 the base's maps are resampled), and rows the base knows nothing of
    for source in (transport_base.ProceduralRows("diffuse", 16, 1024, seed=5),
                   transport_base.ProceduralRows("diffuse", 24, 1024, seed=5), noise):
        rows = source.transport()
        for drop in (0.0, transport_base.MIN_START_DROP):
            monkeypatch.setattr(transport_base, "MIN_START_DROP", drop)
            started = neural.fit(source, "diffuse", neural.FitConfig(epochs=0, **SMALL))
            b = started.info
            assert b["base"]["gain"] >= 0 and b["base"]["start_drop"] >= 0
            # the model the fit starts from, decoded: never above PCA, and what the info says
            actual = np.linalg.norm(rows - started.decode(started.latents(rows))) / np.linalg.norm(rows)
            assert actual <= b["pca_relative_residual"] * (1 + 1e-4)
            if b["base"]["used"]:
                assert actual == pytest.approx(b["base"]["start_relative_residual"], rel=1e-3)
            else:
                assert drop > 0 and b["base"]["start_drop"] < drop and "starts at PCA" in b["base"]["reason"]
                assert actual == pytest.approx(b["pca_relative_residual"], rel=1e-4)
    # a base that is not used leaves the fit exactly as without one
    cfg = dict(epochs=2, **SMALL)
    tried = neural.fit(noise, "diffuse", neural.FitConfig(**cfg))
    assert not tried.info["base"]["used"]
    assert tried.hash == neural.fit(noise, "diffuse", neural.FitConfig(base=False, **cfg)).hash


def test_a_glossy_base_with_a_lobe_core_starts_its_own_rows_where_it_ended(monkeypatch):
    src = transport_base.ProceduralRows("glossy", 16, 768, seed=0)
    cfg = dict(batch=128, glossy_hidden=64, features=16, glossy_core=8)
    base = neural.fit(src, "glossy", neural.FitConfig(epochs=10, base=False, **cfg))
    base.info["latent_rms"] = transport_base.latent_rms(src, base)
    monkeypatch.setattr(transport_base, "load", lambda kind: base)
    b = neural.fit(src, "glossy", neural.FitConfig(epochs=0, **cfg)).info["base"]
    core = src.core(0, src.n_texels, 8)[0]
    resid = src.rows - base.decode(base.latents(src.rows, core))
    np.put_along_axis(resid, core, 0.0, axis=1)  # the cores are exact: off the loss
    ended = np.linalg.norm(resid) / np.linalg.norm(src.rows)
    assert b["used"] and 0.8 < b["gain"] < 1.5
    assert ended * 0.99 < b["start_relative_residual"] <= ended * (1 + 1e-3)


def test_a_model_too_large_for_float16_is_refused(tiny_base, tmp_path):
    import dataclasses

    _, base = tiny_base
    big = dataclasses.replace(base, phi=base.phi * np.float32(1e5) / np.abs(base.phi).max())  # 1e5 > 65504
    with pytest.raises(neural.InputError, match="float16"):
        big.save(str(tmp_path / "big.safetensors"), half=True)
    assert not os.path.exists(tmp_path / "big.safetensors")


def test_models_trained_before_the_base_keep_their_keys(monkeypatch):
    # their stored config has no "base"; loaded back it is FitConfig's default, and the key must
    # not change with it (or every existing model would be refused and trained again)
    monkeypatch.setattr(neural, "transport_key", lambda bake, kind: "the same transport")
    for kind in ("diffuse", "glossy"):
        keys = {neural.source_key(None, kind, (0, -6, 4), neural.FitConfig(base=flag)) for flag in (True, False)}
        assert len(keys) == 1
        assert keys != {neural.source_key(None, kind, (0, -6, 4), neural.FitConfig(epochs=7))}


def test_a_base_of_another_shape_is_not_used_and_the_reason_is_kept(tiny_base, monkeypatch):
    src, base = tiny_base
    monkeypatch.setattr(transport_base, "load", lambda kind: base)
    info = neural.fit(src, "diffuse", neural.FitConfig(epochs=0, batch=128, hidden=32, features=16)).info["base"]
    assert not info["used"] and "64 wide" in info["reason"] and "32 wide" in info["reason"]
    off = neural.fit(src, "diffuse", neural.FitConfig(epochs=0, base=False, **SMALL)).info
    assert off["base"] == {"used": False, "reason": "base off"}
    assert off["relative_residual"] is None  # no epoch: at PCA


def test_the_shipped_bases_load_and_fit_the_default_configuration():
    cfg = neural.FitConfig()
    for kind, hidden in (("diffuse", cfg.hidden), ("glossy", cfg.glossy_hidden)):
        base = transport_base.load(kind)
        assert base is not None, f"{transport_base.base_path(kind)} is missing"
        assert transport_base.compatible(base, kind, hidden, cfg.layers, cfg.features, cfg.w0) is None
        assert base.info["latent_rms"] > 0 and base.info["procedural"]["direction_res"] == transport_base.BASE_RES
        assert os.path.getsize(transport_base.base_path(kind)) < 6 * 2 ** 20  # float16 but for the basis


def test_pretrain_transport_cli_writes_a_base(tmp_path):
    out = tmp_path / "base.safetensors"
    r = subprocess.run([sys.executable, "-m", "nbf_addon", "pretrain-transport", "--kind", "glossy", "--rows", "256",
                        "--epochs", "1", "--json", "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    done = json.loads(r.stdout.strip().splitlines()[-1])
    assert done["done"] and done["kind"] == "glossy"
    model = neural.SceneModel.load(str(out))
    assert model.kind == "glossy" and model.core == neural.FitConfig.glossy_core and model.hash == done["model_hash"]
    assert not os.path.exists(str(out) + ".checkpoint")
    bad = subprocess.run([sys.executable, "-m", "nbf_addon", "pretrain-transport", "--rows", "10", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and "--rows 10" in bad.stderr


def test_a_half_precision_file_loads_as_its_rounded_model(tiny_base, tmp_path):
    _, base = tiny_base
    full, half = str(tmp_path / "full.safetensors"), str(tmp_path / "half.safetensors")
    base.save(full)
    base.save(half, half=True)
    back = neural.SceneModel.load(half)
    assert back.basis.dtype == np.float32 and back.hash == base.rounded_to_half().hash != base.hash
    from safetensors.numpy import load_file

    stored = load_file(half)
    assert stored["basis"].dtype == stored["zscale"].dtype == np.float32
    assert all(v.dtype == np.float16 for k, v in stored.items() if k not in ("basis", "zscale"))
    assert os.path.getsize(half) < os.path.getsize(full) - base.phi.nbytes // 2
    assert np.abs(back.phi - base.phi).max() <= 1e-3 * np.abs(base.phi).max()
    assert neural.SceneModel.load(full).hash == base.hash


def test_a_damaged_base_file_does_not_stop_training(tiny_base, monkeypatch):
    src, _ = tiny_base

    def damaged(kind):
        raise neural.InputError("transport_base_diffuse.safetensors is corrupted (its weights do not match its hash)")

    monkeypatch.setattr(transport_base, "load", damaged)
    info = neural.fit(src, "diffuse", neural.FitConfig(epochs=1, **SMALL)).info
    assert not info["base"]["used"] and "corrupted" in info["base"]["reason"]
    assert info["relative_residual"] is not None
