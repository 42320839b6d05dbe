"""Fixtures of the IK tests: the URDFs of robots/ and tiny MDNs trained once per session."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from colonypick.services.ik.kinematics import Kinematics
from colonypick.services.ik.solver import IKSolver
from colonypick.services.ik.train import Recipe, paper_recipe, train_mdn

ROBOTS = Path(__file__).resolve().parents[2] / "robots"

#: (URDF file, tip link, number of chain joints)
ARMS = {
    "reference": ("reference_arm.urdf", "syringe_tip", 4),
    "gantry": ("gantry.urdf", "syringe_tip", 3),
    "so101": ("so101.urdf", "gripperframe", 5),
    "iiwa": ("kuka_iiwa.urdf", "lbr_iiwa_link_7", 7),
}

TINY = Recipe(
    epochs=30, n_samples=3000, batch_size=256, lr_decay=0.9, lr_decay_every=10, seed=0
)
#: The same with the paper's position-only input.
TINY_PAPER = paper_recipe(epochs=30, n_samples=3000, lr_decay_every=10, seed=0)


@pytest.fixture(autouse=True, scope="session")
def _one_thread() -> None:
    torch.set_num_threads(1)


def kinematics(name: str) -> Kinematics:
    urdf, tip, _ = ARMS[name]
    return Kinematics.from_file(ROBOTS / urdf, tip)


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny MDN folder per arm (a few seconds each), trained on first use."""
    torch.set_num_threads(1)
    out: dict[str, Path] = {}
    for name in ARMS:
        d = tmp_path_factory.mktemp(f"ik_{name}")
        train_mdn(
            kinematics(name), d, TINY, progress=False, plots=(name == "reference"), n_eval=100
        )
        out[name] = d
    d = tmp_path_factory.mktemp("ik_reference_paper")
    train_mdn(kinematics("reference"), d, TINY_PAPER, progress=False, plots=False, n_eval=100)
    out["reference_paper"] = d
    return out


@pytest.fixture(scope="session")
def ref_solver(tiny_models: dict[str, Path]) -> IKSolver:
    return IKSolver.load(tiny_models["reference"])


@pytest.fixture(scope="session")
def ref_paper_solver(tiny_models: dict[str, Path]) -> IKSolver:
    return IKSolver.load(tiny_models["reference_paper"])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)
