"""The neural basis networks and their training, at tiny sizes on the CPU."""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from nbf_addon import datasets, networks, sphere, train  # noqa: E402
from nbf_addon.errors import Cancelled  # noqa: E402


def test_oct_pad_takes_neighbours_across_the_seams():
    n = 8
    x = torch.arange(n * n, dtype=torch.float32).reshape(1, 1, n, n)
    padded = networks.oct_pad(x, 1)
    assert padded.shape == (1, 1, n + 2, n + 2)
    assert torch.equal(padded[0, 0, 1:-1, 1:-1], x[0, 0])  # interior untouched
    dirs = sphere.texel_directions(n)
    step = math.sqrt(sphere.texel_solid_angle(n))
    # every padded border texel is a neighbour on the sphere of the edge texel next to it
    for r in range(n):
        for (pr, pc), (er, ec) in (((r + 1, 0), (r, 0)), ((r + 1, n + 1), (r, n - 1)),
                                   ((0, r + 1), (0, r)), ((n + 1, r + 1), (n - 1, r))):
            src = int(padded[0, 0, pr, pc])
            assert np.arccos(np.clip(dirs[src] @ dirs[er * n + ec], -1, 1)) < 2.5 * step


@pytest.mark.parametrize("n", [16, 32, 64, 128])
def test_latent_is_3x8x8_for_every_map_size(n):
    model = networks.NeuralBasis(n, width=4, hidden=8)
    f = torch.rand(2, n * n)
    z = model.encoder(f)
    assert z.shape == (2, 3, 8, 8)
    assert model.decoder(z).shape == (2, n * n)
    assert networks.LATENT_SIZE / (n * n) == pytest.approx(192 / (n * n))
    assert model.dpi(z, z).shape == (2,) and model.tpi(z, z, z).shape == (2,)
    assert model.rotation(z, networks.rotation_6d(np.stack([np.eye(3)] * 2))).shape == (2, 3, 8, 8)


def test_bad_map_size_is_refused():
    with pytest.raises(ValueError, match="8 times a power of two"):
        networks.Encoder(24)


def test_rotation_6d_is_continuous_across_pi():
    """Euler angles jump at +-pi; the 6D form of the same rotations does not."""
    eps = 1e-4
    for axis in range(3):
        a, b = np.zeros(3), np.zeros(3)
        a[axis], b[axis] = np.pi - eps, -np.pi + eps
        ra, rb = sphere.euler_xyz_matrix(a), sphere.euler_xyz_matrix(b)
        d = networks.rotation_6d(np.stack([ra, rb]))
        assert float((d[0] - d[1]).abs().max()) < 1e-3
        # and 0 vs 2 pi give the same input
        c = np.zeros(3)
        c[axis] = 2 * np.pi
        assert torch.allclose(networks.rotation_6d(np.eye(3)), networks.rotation_6d(sphere.euler_xyz_matrix(c)),
                              atol=1e-6)


def test_normalise_keeps_the_scale_outside_and_zero_maps_at_zero():
    f = torch.tensor([[3.5e4, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    g, s = networks.normalise(f)
    assert torch.allclose(g[0].abs().mean(), torch.tensor(1.0)) and s[1] == 0 and torch.all(g[1] == 0)
    assert torch.allclose(g[0] * s[0], f[0])


def tiny_pools(n=16, seed=0, lights=48, maps=96):
    rng = np.random.default_rng(seed)
    vis = datasets.random_visibility(n, maps, rng)
    return train.Pools(light=datasets.random_lights(n, lights, rng), visibility=vis,
                       transport=datasets.transport(vis, datasets.random_unit(rng, maps, upper=True)),
                       brdf=datasets.random_ggx(n, maps, rng))


@pytest.fixture(scope="module")
def pools():
    return tiny_pools()


def tiny_config(mode, steps=300, **kw):
    settings = dict(n=16, mode=mode, steps=steps, batch=16, lr=1e-3, epoch_steps=20, joint_epochs=5,
                    refresh_epochs=5, checkpoint_every=100, width=8, hidden=32)
    settings.update(kw)
    return train.TrainConfig(**settings)


# Tiny networks fitting a small fixed set in 300 steps: the bounds show that gradients flow and
# the networks have the capacity to learn, not the product's accuracy (docs/benchmarks.md).
@pytest.mark.parametrize("mode, factor, bound", [("dpi", 2.5, 0.6), ("tpi", 2.0, 0.9)])
def test_product_integral_networks_learn(tmp_path, mode, factor, bound):
    small = tiny_pools(lights=8, maps=16)
    torch.manual_seed(0)
    model = networks.NeuralBasis(16, width=8, hidden=32)
    before = train.evaluate(model, small, mode)
    cfg = tiny_config(mode, recon_weight=0.0, joint_epochs=100)
    model, state = train.train(small, cfg, str(tmp_path / "m.safetensors"), model=model)
    after = train.evaluate(model, small, mode)
    first, last = state.losses[0][1], state.losses[-1][1]
    print(f"{mode}: relative integral error {before:.3f} -> {after:.3f}; loss {first:.3f} -> {last:.3f}")
    assert last < first / factor, state.losses
    assert after < bound and after < before


def reconstruction_error(model, maps):
    with torch.no_grad():
        f, _ = networks.normalise(maps)
        return float((model.decoder(model.encoder(f)) - f).abs().mean())


def test_representation_network_learns_to_reconstruct(pools, tmp_path):
    torch.manual_seed(0)
    model = networks.NeuralBasis(16, width=8, hidden=32)
    maps = pools.pools["transport"][:32]
    before = reconstruction_error(model, maps)
    cfg = tiny_config("dpi", recon_weight=1.0, gradient_weight=0.0, joint_epochs=100, steps=200)
    model, _ = train.train(pools, cfg, str(tmp_path / "p.safetensors"), model=model)
    after = reconstruction_error(model, maps)
    print(f"P: mean |decoded - map| {before:.3f} -> {after:.3f}")
    assert after < 0.6 * before


def test_rotation_network_learns_and_its_output_is_continuous_across_0_and_2pi(pools, tmp_path):
    cfg = tiny_config("rotation", steps=300)
    cfg.lr = 3e-4
    model, state = train.train(pools, cfg, str(tmp_path / "r.safetensors"))
    assert state.losses[-1][1] < state.losses[0][1] / 1.1, state.losses
    # the trained R, swept about an axis through 0 = 2 pi: no jump where the angle wraps
    with torch.no_grad():
        f, _ = networks.normalise(pools.pools["light"][:1])
        z = model.encoder(f)
        axis = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
        angles = np.concatenate([np.linspace(2 * np.pi - 0.2, 2 * np.pi, 11), np.linspace(0.0, 0.2, 11)])
        mats = [_rodrigues(axis, a) for a in angles]
        out = torch.stack([model.rotation(z, networks.rotation_6d(m[None]))[0] for m in mats]).flatten(1)
        steps = (out[1:] - out[:-1]).norm(dim=1)
        assert torch.allclose(out[10], out[11], atol=1e-5)  # 2 pi and 0: the same rotation, the same latent
        assert float(steps.max()) < 3.0 * float(steps.median()) + 1e-6  # the wrap is no bigger than any step


def _rodrigues(axis, angle):
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_same_seed_same_weights(pools, tmp_path):
    a, _ = train.train(pools, tiny_config("dpi", steps=30), str(tmp_path / "a.safetensors"))
    b, _ = train.train(pools, tiny_config("dpi", steps=30), str(tmp_path / "b.safetensors"))
    assert train.model_hash(a) == train.model_hash(b)


def test_cancel_then_resume_equals_an_uninterrupted_run(pools, tmp_path):
    full, _ = train.train(pools, tiny_config("dpi", steps=60), str(tmp_path / "full.safetensors"))
    path = str(tmp_path / "part.safetensors")
    calls = {"n": 0}

    def cancel_after_some():
        calls["n"] += 1
        return calls["n"] > 25

    with pytest.raises(Cancelled, match="resumes from"):
        train.train(pools, tiny_config("dpi", steps=60), path, cancelled=cancel_after_some)
    _, _, _, state, _ = train.load_checkpoint(path)
    assert state.step == 25
    resumed, state = train.train(pools, tiny_config("dpi", steps=60), path)
    assert state.step == 60
    assert train.model_hash(resumed) == train.model_hash(full)


def test_a_nan_loss_stops_with_a_message_and_keeps_the_last_good_checkpoint(pools, tmp_path):
    path = str(tmp_path / "m.safetensors")
    train.train(pools, tiny_config("dpi", steps=20, checkpoint_every=10), path)
    good = train.model_hash(train.load_checkpoint(path)[0])
    bad = train.Pools(light=pools.pools["light"].numpy() * np.float32(np.nan), transport=pools.pools["transport"])
    with pytest.raises(train.TrainingDiverged, match="diverged at step 20.*last good checkpoint"):
        train.train(bad, tiny_config("dpi", steps=40, checkpoint_every=10), path)
    assert train.model_hash(train.load_checkpoint(path)[0]) == good


def test_checkpoints_are_safetensors_and_foreign_files_are_refused(tmp_path):
    from safetensors.torch import save_file

    path = str(tmp_path / "other.safetensors")
    save_file({"w": torch.zeros(2)}, path, metadata={"format": "something-else"})
    with pytest.raises(Exception, match="not an NBF model"):
        train.load_checkpoint(path)


def test_evaluation_hdris_are_refused_for_training():
    with pytest.raises(Exception, match="evaluation only"):
        datasets.light_map(16, "sunset", np.eye(3))


def test_ggx_slices_are_finite_and_sharpen_with_lower_roughness():
    view = np.array([0.3, 0.0, 0.95])
    rough = datasets.ggx_slice(32, 0.9, view)
    sharp = datasets.ggx_slice(32, 0.2, view)
    assert np.isfinite(rough).all() and np.isfinite(sharp).all() and (rough >= 0).all()
    assert sharp.max() > 5 * rough.max()
