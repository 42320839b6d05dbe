"""The trained model that ships for the reference arm."""

from __future__ import annotations

import numpy as np
import pytest

from colonypick.services.ik.config import DEFAULT_CAMERA_MODEL, DEFAULT_MODEL, IKConfig
from colonypick.services.ik.kinematics import urdf_sha256
from colonypick.services.ik.service import IKHandlers
from colonypick.services.ik.solver import IKSolver, SolveOptions
from colonypick.services.ik.train import Recipe
from tests.ik.conftest import ROBOTS


@pytest.fixture(scope="module")
def shipped() -> IKSolver:
    return IKSolver.load(DEFAULT_MODEL)


def test_it_was_trained_on_robots_reference_arm_with_the_default_recipe(shipped: IKSolver) -> None:
    """Fails when the URDF changes without retraining (see services/ik/README.md)."""
    assert shipped.kin.urdf_sha256 == urdf_sha256((ROBOTS / "reference_arm.urdf").read_text())
    assert shipped.kin.tip_link == "syringe_tip"
    assert shipped.recipe == {**Recipe().__dict__}
    assert shipped.conditioned
    # The aim: the raw MDN prediction below the paper's ~1 mm (eval.json, fresh targets).
    assert shipped.metrics["raw_error_mm_median"] < 1.0
    assert shipped.metrics["down_raw_error_mm_median"] < 1.0


def test_it_solves_the_source_dish_with_the_syringe_down(shipped: IKSolver) -> None:
    rng = np.random.default_rng(4)
    r = 0.044 * np.sqrt(rng.random(100))
    a = rng.uniform(0, 2 * np.pi, 100)
    x = np.stack([0.18 + r * np.cos(a), r * np.sin(a), np.full(100, 0.010)], axis=1)
    res = shipped.solve(x, SolveOptions(approach=True))
    assert res.ok.all()
    assert np.median(res.raw_error_m) < 0.02


def test_default_config_serves_the_syringe_and_the_camera() -> None:
    cfg = IKConfig()
    assert cfg.resolved_extra_models() == [str(DEFAULT_CAMERA_MODEL)]
    handlers = IKHandlers.from_config(cfg)
    assert set(handlers.solvers) == {"syringe_tip", "camera_optical"}
    cam = handlers.solvers["camera_optical"]
    res = cam.solve(np.array([0.18, 0.0, 0.17]), SolveOptions(approach=True))
    assert res.ok[0]
    np.testing.assert_allclose(res.joints[0], [0.0, 0.1950, 0.0382, 0.5522], atol=2e-3)
