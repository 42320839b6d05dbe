"""The MDN, its loss, training, the dataset file and the model folder."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from colonypick.services.ik.dataset import IKDataset, make_dataset
from colonypick.services.ik.kinematics import KinematicsError
from colonypick.services.ik.mdn import MDN, Normaliser, NumpyMDN, mdn_nll
from tests.ik.conftest import kinematics


def test_nll_equals_the_gaussian_log_density_for_one_component() -> None:
    mu = torch.tensor([[[0.3, -0.2]]])
    sigma = torch.tensor([[[0.5, 2.0]]])
    y = torch.tensor([[1.0, 1.0]])
    log_pi = torch.zeros(1, 1)
    expected = -sum(
        -0.5 * ((yy - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
        for yy, m, s in [(1.0, 0.3, 0.5), (1.0, -0.2, 2.0)]
    )
    assert float(mdn_nll(log_pi, mu, sigma, y)) == pytest.approx(expected, rel=1e-6)


def test_nll_stays_finite_far_from_every_mode() -> None:
    """log-sum-exp: a naive sum of densities would underflow to log(0) = -inf here."""
    log_pi = torch.log_softmax(torch.tensor([[0.0, 1.0, -1.0]]), dim=-1)
    mu = torch.zeros(1, 3, 4)
    sigma = torch.full((1, 3, 4), 1e-4)
    y = torch.full((1, 4), 0.9)
    loss = mdn_nll(log_pi, mu, sigma, y)
    assert torch.isfinite(loss) and float(loss) > 1e6


def test_forward_shapes_and_positive_std() -> None:
    model = MDN(n_joints=4, k=5)
    log_pi, mu, sigma = model(torch.randn(7, 3))
    assert log_pi.shape == (7, 5) and mu.shape == (7, 5, 4) and sigma.shape == (7, 5, 4)
    assert torch.allclose(log_pi.exp().sum(-1), torch.ones(7))
    assert bool((sigma > 0).all())
    assert sum(isinstance(m, torch.nn.SiLU) for m in model.modules()) == 3


def test_numpy_network_matches_torch(rng: np.random.Generator) -> None:
    torch.manual_seed(0)
    model = MDN(n_joints=3, k=4).eval()
    norm = Normaliser(
        x_mean=np.array([0.1, 0.0, 0.1]), x_std=np.array([0.05, 0.05, 0.05]),
        q_lower=np.array([-1.0, -2.0, 0.0]), q_upper=np.array([1.0, 2.0, 0.3]),
    )
    pos = rng.normal(0.1, 0.05, size=(6, 3))
    pi, mu = NumpyMDN(model, norm)(pos)
    with torch.no_grad():
        log_pi, mu_t, _ = model(torch.as_tensor(norm.x(pos), dtype=torch.float32))
    np.testing.assert_allclose(pi, log_pi.exp().numpy(), atol=1e-5)
    np.testing.assert_allclose(
        mu, norm.q_inv(np.clip(mu_t.numpy(), -1, 1)), atol=1e-5
    )
    assert np.all(mu >= norm.q_lower) and np.all(mu <= norm.q_upper)


def test_dataset_round_trip_and_hash(tmp_path: Path) -> None:
    kin = kinematics("reference")
    ds = make_dataset(kin, 500, seed=3)
    assert ds.joints.shape == (500, 4) and ds.positions.shape == (500, 3)
    assert kin.within_limits(ds.joints).all()
    np.testing.assert_allclose(kin.fk(ds.joints), ds.positions, atol=1e-7)
    path = ds.save(tmp_path / "d")
    back = IKDataset.load(path)
    np.testing.assert_array_equal(back.joints, ds.joints)
    assert back.urdf_sha256 == kin.urdf_sha256 and back.joint_names == kin.chain_names
    back.check_matches(kin)
    with pytest.raises(KinematicsError, match="another URDF"):
        back.check_matches(kinematics("gantry"))


def test_trained_model_folder(tiny_models: dict[str, Path]) -> None:
    d = tiny_models["reference"]
    for name in ("model.pt", "robot.urdf", "seeds.npz", "metrics.json", "loss.png",
                 "workspace_error.png"):
        assert (d / name).stat().st_size > 0, name
    ckpt = torch.load(d / "model.pt", weights_only=True)
    assert ckpt["recipe"]["epochs"] == 30 and ckpt["recipe"]["k"] == 5
    losses = ckpt["loss_history"]
    assert len(losses) == 30 and losses[-1] < losses[0]
    metrics = json.loads((d / "metrics.json").read_text())
    assert metrics["raw_error_mm_median"] > 0 and metrics["train_wall_s"] > 0


def test_paper_recipe_is_the_papers_and_the_default_adds_the_pitch() -> None:
    from colonypick.services.ik.train import RECIPES, Recipe, paper_recipe

    r = paper_recipe()
    assert (r.condition, r.k, r.hidden, r.layers, r.lr, r.lr_decay, r.lr_decay_every, r.epochs,
            r.batch_size, r.n_samples) == ("position", 5, 128, 3, 1e-2, 0.9, 100, 1000, 256, 10_000)
    d = Recipe()
    assert (d.condition, d.k, d.hidden, d.layers, d.lr) == ("pitch", 5, 128, 3, 1e-2)
    assert paper_recipe(epochs=7).epochs == 7
    assert RECIPES["paper"]() == paper_recipe() and RECIPES["default"]() == Recipe()
    with pytest.raises(ValueError):
        Recipe(condition="orientation")


def test_pitch_conditioned_and_paper_networks(tiny_models: dict[str, Path]) -> None:
    from colonypick.services.ik.solver import IKSolver

    cond = IKSolver.load(tiny_models["reference"])
    paper = IKSolver.load(tiny_models["reference_paper"])
    assert cond.conditioned and cond.net.in_dim == 4 and len(cond.net.norm.x_mean) == 4
    assert not paper.conditioned and paper.net.in_dim == 3
    x = cond.kin.fk(cond.kin.sample(5, np.random.default_rng(0)))
    with pytest.raises(ValueError, match="pitch"):
        cond.net(x)
    # The pitch input changes the answer (it is really used) ...
    _, mu0 = cond.net(x, 0.0)
    _, mu1 = cond.net(x, 1.0)
    assert np.abs(mu0 - mu1).max() > 1e-3
    # ... and a scalar pitch means the same pitch for every target.
    np.testing.assert_allclose(cond.net(x, np.zeros(5))[1], mu0)
