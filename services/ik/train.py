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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.ik.dataset import IKDataset, make_dataset
from services.ik.kinematics import Kinematics

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "colonypick-ik-mdn/1"
N_SEEDS = 4096


@dataclass
class Recipe:
    """Training hyper-parameters; the defaults are the paper's recipe."""

    k: int = 5
    hidden: int = 128
    layers: int = 3
    lr: float = 1e-2
    lr_decay: float = 0.9
    lr_decay_every: int = 100
    epochs: int = 1000
    batch_size: int = 256
    n_samples: int = 10_000
    grad_clip: float = 10.0
    seed: int = 0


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

    from services.ik.mdn import MDN, Normaliser, NumpyMDN, mdn_nll

    recipe = recipe or Recipe()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if dataset is None:
        dataset = make_dataset(kin, recipe.n_samples, seed=recipe.seed, device=device)
    dataset.check_matches(kin)

    torch.manual_seed(recipe.seed)
    norm = Normaliser(
        x_mean=dataset.positions.mean(axis=0),
        x_std=np.maximum(dataset.positions.std(axis=0), 1e-6),
        q_lower=kin.lower.copy(),
        q_upper=kin.upper.copy(),
    )
    x = torch.as_tensor(norm.x(dataset.positions), dtype=torch.float32, device=device)
    y = torch.as_tensor(norm.q(dataset.joints), dtype=torch.float32, device=device)
    model = MDN(kin.n, k=recipe.k, hidden=recipe.hidden, layers=recipe.layers).to(device)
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
    err_mm = np.linalg.norm(kin.fk(net.predict(p_eval)) - p_eval, axis=1) * 1e3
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
