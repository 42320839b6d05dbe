"""Train the paper's MDN for one URDF chain and write a self-contained model folder.

A model folder holds ``model.pt`` (weights, architecture, normaliser, recipe, metrics, the chain's
joint names, the URDF hash), ``robot.urdf`` (the URDF it was trained on), ``seeds.npz`` (a subset
of the training pairs the solver uses as extra starting points when no mode converges),
``metrics.json``, ``loss.png`` and ``workspace_error.png``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from colonypick.services.ik.dataset import IKDataset, make_dataset
from colonypick.services.ik.kinematics import Kinematics

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "colonypick-ik-mdn/1"
N_SEEDS = 4096


@dataclass
class Recipe:
    """Training hyper-parameters (the default recipe; :func:`paper_recipe` gives the paper's).

    The paper's network (K = 5 Gaussians, 3 x 128 SiLU, NLL, Adam from lr 1e-2, step decay) with
    three changes that bring the raw prediction of the redundant reference arm below 1 mm:

    - ``condition="pitch"`` feeds the tool pitch (angle of ``pitch_axis`` in the tip frame from
      straight down, from FK of each sampled configuration) as a fourth input. One point and one
      pitch leave a few discrete configurations instead of a curve, so a mode's mean lies on a
      solution, not between them. ``condition="position"`` is the paper's input.
    - 30,000 samples (the dataset is cheap: FK of uniform joints) in batches of 512.
    - 500 epochs with lr x 0.6 every 50 (ends at 6e-5 instead of the paper's 3.5e-3, which is
      too coarse for sub-millimetre means); 29k optimiser steps against the paper's 39k.
    """

    condition: str = "pitch"
    pitch_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    k: int = 5
    hidden: int = 128
    layers: int = 3
    lr: float = 1e-2
    lr_decay: float = 0.6
    lr_decay_every: int = 50
    epochs: int = 500
    batch_size: int = 512
    n_samples: int = 30_000
    grad_clip: float = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        self.pitch_axis = tuple(float(v) for v in self.pitch_axis)  # type: ignore[assignment]


#: Network inputs: the tip position alone (the paper), or the position and the tool pitch.
CONDITIONS = ("position", "pitch")
#: Straight down in the base frame: the reference of the tool pitch.
DOWN = (0.0, 0.0, -1.0)


#: The paper's recipe: position input, 10,000 pairs, batch 256, 1000 epochs, lr x 0.9 every 100.
PAPER = {
    "condition": "position", "lr_decay": 0.9, "lr_decay_every": 100, "epochs": 1000,
    "batch_size": 256, "n_samples": 10_000,
}


def paper_recipe(**overrides: Any) -> Recipe:
    """The paper's recipe exactly (:data:`PAPER`), with optional field overrides."""
    return Recipe(**{**PAPER, **overrides})


#: Named recipes of ``colonypick ik train --recipe``.
RECIPES: dict[str, Callable[..., Recipe]] = {"default": Recipe, "paper": paper_recipe}


def training_inputs(kin: Kinematics, dataset: IKDataset, recipe: Recipe) -> np.ndarray:
    """Network inputs in SI units, shape (N, 3) positions [m] or (N, 4) with the pitch [rad]."""
    if recipe.condition == "position":
        return dataset.positions
    pitch = kin.tool_pitch(dataset.joints, recipe.pitch_axis, DOWN)
    return np.concatenate([dataset.positions, pitch[:, None]], axis=1)


def train_mdn(
    kin: Kinematics,
    out_dir: str | Path,
    recipe: Recipe | None = None,
    dataset: IKDataset | None = None,
    device: str = "cpu",
    progress: bool = True,
    plots: bool = True,
    n_eval: int = 1000,
) -> dict[str, Any]:
    """Train an MDN on ``dataset`` (made fresh when None) and write the model folder.

    Args:
        kin: the chain (URDF + tip link).
        out_dir: model folder, created.
        recipe: hyper-parameters (default: the paper's).
        dataset: training pairs; must match ``kin`` (URDF hash and tip).
        device: torch device for training.
        progress: show a tqdm bar over epochs.
        plots: write ``loss.png`` and ``workspace_error.png``.
        n_eval: fresh targets for the raw-MDN error in the metrics.

    Returns:
        the metrics dict (also in ``metrics.json``).
    """
    import torch
    from tqdm import tqdm

    from colonypick.services.ik.mdn import MDN, Normaliser, NumpyMDN, mdn_nll

    recipe = recipe or Recipe()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if dataset is None:
        dataset = make_dataset(kin, recipe.n_samples, seed=recipe.seed, device=device)
    dataset.check_matches(kin)

    torch.manual_seed(recipe.seed)
    inputs = training_inputs(kin, dataset, recipe)
    norm = Normaliser(
        x_mean=inputs.mean(axis=0),
        x_std=np.maximum(inputs.std(axis=0), 1e-6),
        q_lower=kin.lower.copy(),
        q_upper=kin.upper.copy(),
    )
    x = torch.as_tensor(norm.x(inputs), dtype=torch.float32, device=device)
    y = torch.as_tensor(norm.q(dataset.joints), dtype=torch.float32, device=device)
    model = MDN(
        kin.n, k=recipe.k, hidden=recipe.hidden, layers=recipe.layers, in_dim=inputs.shape[1]
    ).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=recipe.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, recipe.lr_decay_every, gamma=recipe.lr_decay)
    n = x.shape[0]
    losses: list[float] = []
    t0 = time.perf_counter()
    bar = tqdm(range(recipe.epochs), desc="mdn", disable=not progress, unit="epoch")
    gen = torch.Generator(device="cpu").manual_seed(recipe.seed)
    for _ in bar:
        perm = torch.randperm(n, generator=gen).to(device)
        total = 0.0
        for i in range(0, n, recipe.batch_size):
            idx = perm[i : i + recipe.batch_size]
            log_pi, mu, sigma = model(x[idx])
            loss = mdn_nll(log_pi, mu, sigma, y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if recipe.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.grad_clip)
            opt.step()
            total += float(loss.detach()) * idx.shape[0]
        sched.step()
        losses.append(total / n)
        bar.set_postfix(nll=f"{losses[-1]:.3f}")
    train_s = time.perf_counter() - t0
    model = model.cpu().eval()

    # Raw MDN error (heaviest mode, no refinement) on fresh targets.
    rng = np.random.default_rng(recipe.seed + 1)
    q_eval = kin.sample(n_eval, rng)
    p_eval = kin.fk(q_eval)
    net = NumpyMDN(model, norm)
    # For a pitch-conditioned net: the pitch of the configuration that generated each target.
    pitch_eval = kin.tool_pitch(q_eval, recipe.pitch_axis, DOWN) if net.conditioned else None
    err_mm = np.linalg.norm(kin.fk(net.predict(p_eval, pitch_eval)) - p_eval, axis=1) * 1e3
    metrics = {
        "train_wall_s": round(train_s, 2),
        "final_nll": losses[-1],
        "raw_error_mm_median": float(np.median(err_mm)),
        "raw_error_mm_p90": float(np.percentile(err_mm, 90)),
        "n_samples": len(dataset),
        "device": device,
    }
    log.info("trained %s/%s in %.1f s: %s", kin.robot_name, kin.tip_link, train_s, metrics)

    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "model_config": model.config(),
            "state_dict": model.state_dict(),
            "normaliser": norm.to_dict(),
            "recipe": asdict(recipe),
            "metrics": metrics,
            "loss_history": losses,
            "robot_name": kin.robot_name,
            "tip_link": kin.tip_link,
            "base_link": kin.base_link,
            "joint_names": list(kin.chain_names),
            "urdf_sha256": kin.urdf_sha256,
        },
        out / "model.pt",
    )
    (out / "robot.urdf").write_text(kin.urdf_text, encoding="utf-8")
    keep = np.random.default_rng(recipe.seed + 2).permutation(len(dataset))[:N_SEEDS]
    np.savez_compressed(
        out / "seeds.npz",
        joints=dataset.joints[keep].astype(np.float32),
        positions=dataset.positions[keep].astype(np.float32),
    )
    (out / "metrics.json").write_text(
        json.dumps({"recipe": asdict(recipe), **metrics}, indent=2) + "\n", encoding="utf-8"
    )
    if plots:
        _plots(out, losses, p_eval, err_mm, kin.robot_name)
    return metrics


def _plots(out: Path, losses: list[float], pos: np.ndarray, err_mm: np.ndarray, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(np.arange(1, len(losses) + 1), losses)
    ax.set_xlabel("epoch")
    ax.set_ylabel("NLL (normalised joints)")
    ax.set_title(f"MDN training: {name}")
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=100)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    vmax = float(np.percentile(err_mm, 95))
    for ax, (i, j, label) in zip(axes, [(0, 1, "top (x, y)"), (0, 2, "side (x, z)")], strict=True):
        sc = ax.scatter(pos[:, i] * 1e3, pos[:, j] * 1e3, c=err_mm, s=6, cmap="viridis", vmax=vmax)
        ax.set_xlabel("xyz"[i] + " [mm]")
        ax.set_ylabel("xyz"[j] + " [mm]")
        ax.set_title(label)
        ax.set_aspect("equal", adjustable="datalim")
    fig.colorbar(sc, ax=axes, label="raw MDN position error [mm]")
    fig.suptitle(f"raw MDN error over the workspace (median {np.median(err_mm):.2f} mm)")
    fig.savefig(out / "workspace_error.png", dpi=100)
    plt.close(fig)
