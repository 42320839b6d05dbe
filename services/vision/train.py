"""Train the U-Net: the paper's recipe as defaults (AdamW 5e-4, batch 8, 80 epochs, BCE).

`train(TrainConfig(...))` is what `colonypick vision train` runs. Validation IoU and Dice are
computed every epoch on the held-out 20 % (originals only, no augmentation, whole images at the
inference scale); the checkpoint with the best validation IoU is kept, with its recipe, a
description of the data and the metrics, and a PNG of the training curves beside it.
"""

from __future__ import annotations

import json
import logging
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from colonypick.services.vision.data import Pair, SegDataset, describe, split
from colonypick.services.vision.defaults import RECIPE_CROP_PX, RECIPE_INPUT_SIZE

logger = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Recipe of one training run (defaults: the paper's, at this project's model size)."""

    train_pairs: list[Pair]
    out: Path
    val_pairs: list[Pair] | None = None  # None: a seeded 80/20 split of train_pairs
    epochs: int = 80
    batch_size: int = 8
    lr: float = 5e-4
    weight_decay: float = 1e-2
    dice_weight: float = 1.0  # 0 = BCE only (the paper); BCE + Dice by default
    # Dice of each image (crop) averaged over the batch, rather than one Dice of the batch's
    # pixels pooled: the way the evaluation averages IoU, so a crop with a few small colonies,
    # or none, weighs as much as a crowded one
    dice_per_image: bool = False
    pos_weight: float = 1.0  # BCE weight of colony pixels (>1 favours recall)
    init: Path | None = None  # warm start from this checkpoint (same architecture)
    augment_factor: int = 16
    zoom: float = 0.0  # fraction of augmented copies that zoom in x1.5-3
    gap: bool = False  # cut touching colonies apart in the targets (separation borders)
    ink: float = 0.0  # fraction of augmented copies with pen writing drawn on the background
    # box-labelled tiles (the real photos, few beside the renders) appear this many times in the
    # training split, each time with other augmentations; the split is made first, so no copy
    # of a validation tile is trained on
    tile_repeat: int = 1
    # hard examples (needs `init`): the `hard` share of the training split's mask-labelled images
    # that the initial model segments worst (lowest IoU, whole images at `input_size`) appear
    # `hard_repeat` times in all, each time with other augmentations
    hard: float = 0.0
    hard_repeat: int = 2
    # the recipe's input size and crops (see defaults.RECIPE_INPUT_SIZE) and the architecture of
    # the shipped weights: 2x2 space-to-depth, 16 channels at the top, capped at 64 below; the
    # checkpoint records its input size, and inference follows it
    input_size: tuple[int, int] = RECIPE_INPUT_SIZE
    crop: tuple[int, int] | None = (RECIPE_CROP_PX, RECIPE_CROP_PX)
    base: int = 16
    depth: int = 4
    s2d: int = 2  # space-to-depth factor of the U-Net (see UNetConfig)
    max_channels: int = 64  # channel cap of the deeper levels (0: none)
    focus: float = 0.5  # share of augmented crops centred on a colony
    val_fraction: float = 0.2
    seed: int = 0
    device: str = "auto"
    loader_workers: int = 0  # processes preparing augmented batches (0 = this one)
    threads: int = 1  # one thread: on a shared CPU, 2+ threads were 20x slower per step
    # a time budget: the one-cycle schedule then follows the elapsed fraction of it (so the
    # learning rate anneals within the budget whatever the machine's speed) and training stops
    # when it is spent, with a last validation
    max_minutes: float | None = None
    model_name: str = "unet"
    extra_meta: dict[str, Any] = field(default_factory=dict)


def soft_dice_loss(logits: Any, target: Any, eps: float = 1.0, per_image: bool = False) -> Any:
    """1 - soft Dice; logits and target (B, 1, H, W).

    Over the batch's pixels pooled, or with `per_image` the mean over the batch of each image's
    own (an image without colonies then scores 1 - eps / (eps + its summed probability)).
    """
    import torch

    p = torch.sigmoid(logits)
    dims = (1, 2, 3) if per_image else (0, 1, 2, 3)
    inter = (p * target).sum(dims)
    dice = (2 * inter + eps) / (p.sum(dims) + target.sum(dims) + eps)
    return 1 - dice.mean()


def mask_scores(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    """(IoU, Dice, pixel accuracy) of binary masks (H, W); IoU = Dice = 1 when both are empty."""
    p = pred.astype(bool)
    g = gt.astype(bool)
    inter = float(np.logical_and(p, g).sum())
    union = float(np.logical_or(p, g).sum())
    total = float(p.sum() + g.sum())
    iou = 1.0 if union == 0 else inter / union
    dice = 1.0 if total == 0 else 2 * inter / total
    acc = float((p == g).mean())
    return iou, dice, acc


def repeat_tiles(pairs: list[Pair], n: int) -> list[Pair]:
    """`pairs` with each box-labelled tile (kind "yolo") present `n` times in all."""
    return pairs + [p for p in pairs if p.kind == "yolo"] * (max(1, n) - 1)


def repeat_hardest(pairs: list[Pair], ious: Sequence[float], fraction: float, n: int
                   ) -> tuple[list[Pair], list[int]]:
    """`pairs` with the `fraction` of its mask-labelled ones of lowest IoU present `n` times.

    ious: one per pair (those of box-labelled tiles are ignored). Returns the pairs and the
    indices of those repeated, worst first.
    """
    if len(ious) != len(pairs):
        raise ValueError(f"{len(ious)} IoUs for {len(pairs)} pairs")
    masks = [i for i, p in enumerate(pairs) if p.kind != "yolo"]
    k = round(fraction * len(masks)) if n > 1 else 0
    worst = sorted(masks, key=lambda i: (ious[i], i))[:max(0, k)]
    return list(pairs) + [pairs[i] for i in worst] * (n - 1), worst


def _collate(batch: list[tuple[Any, Any]]) -> tuple[Any, Any]:
    import torch

    xs, ys = zip(*batch, strict=True)
    return torch.stack(list(xs)), torch.stack(list(ys))


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run one training; returns the metrics written into the checkpoint's meta.

    Writes `cfg.out` (the best checkpoint), `<out>.json` (recipe + metrics) and
    `<out stem>_curves.png`.
    """
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from colonypick.services.vision.model import count_parameters, create_model, save_checkpoint

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    device = cfg.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if cfg.val_pairs is None:
        tr_idx, va_idx = split(len(cfg.train_pairs), cfg.val_fraction, cfg.seed)
        train_pairs = [cfg.train_pairs[i] for i in tr_idx]
        val_pairs = [cfg.train_pairs[i] for i in va_idx]
    else:
        train_pairs, val_pairs = list(cfg.train_pairs), list(cfg.val_pairs)
    if not train_pairs or not val_pairs:
        raise ValueError("need at least one training and one validation image")
    if cfg.hard > 0 and cfg.init is None:
        raise ValueError("hard examples are those the initial model gets wrong: give init")
    if cfg.hard > 0 and cfg.hard_repeat < 2:
        raise ValueError(f"hard_repeat must be >= 2 to repeat anything, got {cfg.hard_repeat}")
    model = create_model(cfg.model_name, base=cfg.base, depth=cfg.depth, s2d=cfg.s2d,
                         max_channels=cfg.max_channels).to(device)
    multiple = model.cfg.pad_multiple
    if cfg.crop is not None and (cfg.crop[0] % multiple or cfg.crop[1] % multiple):
        raise ValueError(f"crop {cfg.crop} must be a multiple of {multiple} for this model")
    if cfg.init is not None:
        from colonypick.services.vision.model import load_checkpoint as _load

        init_model, _ = _load(cfg.init)
        model.load_state_dict(init_model.state_dict())
        logger.info("warm start from %s", cfg.init)
    hard_desc: dict[str, Any] | None = None
    ds_pairs = train_pairs
    if cfg.hard > 0:
        renders = [p for p in train_pairs if p.kind != "yolo"]  # tiles have their own repeat
        scored = iter(_scores(model, SegDataset(renders, cfg.input_size, 1, None, cfg.seed,
                                                gap=cfg.gap, pad_multiple=multiple),
                              device)["iou"])
        ious = [next(scored) if p.kind != "yolo" else math.nan for p in train_pairs]
        ds_pairs, worst = repeat_hardest(train_pairs, ious, cfg.hard, cfg.hard_repeat)
        hard_desc = {"fraction": cfg.hard, "repeat": cfg.hard_repeat, "images": len(worst),
                     "iou_at_most": ious[worst[-1]] if worst else None}
        logger.info("hard examples: %s", hard_desc)
    ds_pairs = repeat_tiles(ds_pairs, cfg.tile_repeat)
    ds = SegDataset(ds_pairs, cfg.input_size, cfg.augment_factor, cfg.crop, cfg.seed,
                    zoom_fraction=cfg.zoom, ink_fraction=cfg.ink, gap=cfg.gap,
                    focus=cfg.focus)
    val_ds = SegDataset(val_pairs, cfg.input_size, 1, None, cfg.seed, gap=cfg.gap,
                        pad_multiple=multiple)
    gen = torch.Generator().manual_seed(cfg.seed)
    if cfg.loader_workers > 0:
        ds.preload()  # the forked workers share the decoded images
    loader: DataLoader[Any] = DataLoader(
        ds,  # type: ignore[arg-type]  # a map-style dataset: __len__ and __getitem__
        batch_size=cfg.batch_size, shuffle=True, generator=gen, collate_fn=_collate,
        drop_last=len(ds) > cfg.batch_size, num_workers=cfg.loader_workers,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = max(1, cfg.epochs * len(loader))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps,
                                                pct_start=0.1)
    bce = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor([cfg.pos_weight], device=device))
    history: list[dict[str, float]] = []
    best: dict[str, Any] = {"val_iou": -1.0}
    t_start = time.time()
    recipe = {k: v for k, v in asdict(cfg).items()
              if k not in ("train_pairs", "val_pairs", "out", "extra_meta")}
    recipe["device"] = device
    data_desc = {"train": describe(train_pairs), "val": describe(val_pairs),
                 "augment_factor": cfg.augment_factor}
    if hard_desc is not None:
        data_desc["hard"] = hard_desc
    logger.info("training %d params on %s: %d train / %d val images (x%d aug)",
                count_parameters(model), device, len(train_pairs), len(val_pairs),
                cfg.augment_factor)
    out_of_time = False
    for epoch in range(cfg.epochs):
        ds.epoch = epoch
        model.train()
        losses = []
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False, unit="batch")
        for x, y in bar:
            x, y = x.to(device), y.to(device)
            logits = model(x)
            loss = bce(logits, y)
            if cfg.dice_weight > 0:
                loss = loss + cfg.dice_weight * soft_dice_loss(logits, y,
                                                               per_image=cfg.dice_per_image)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{losses[-1]:.3f}")
            if cfg.max_minutes is not None:
                frac = (time.time() - t_start) / (60 * cfg.max_minutes)
                for g in opt.param_groups:
                    g["lr"] = one_cycle_lr(cfg.lr, min(frac, 1.0))
                if frac >= 1.0:
                    out_of_time = True
                    break
            else:
                sched.step()
        val = evaluate_masks(model, val_ds, device)
        row = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), **val,
               "elapsed_s": time.time() - t_start}
        history.append(row)
        tqdm.write(f"epoch {epoch + 1}: loss {row['train_loss']:.4f} val_loss "
                   f"{val['val_loss']:.4f} IoU {val['val_iou']:.4f} Dice {val['val_dice']:.4f}")
        if val["val_iou"] > best["val_iou"]:
            best = {**val, "epoch": epoch + 1}
            meta = _meta(cfg, recipe, data_desc, best, history, model, t_start)
            save_checkpoint(cfg.out, model, meta)
        if out_of_time:
            logger.info("time budget of %.1f min reached after epoch %d", cfg.max_minutes,
                        epoch + 1)
            break
    # rewrite the best checkpoint's meta with the full history
    from colonypick.services.vision.model import load_checkpoint

    best_model, _ = load_checkpoint(cfg.out)
    meta = _meta(cfg, recipe, data_desc, best, history, best_model, t_start)
    save_checkpoint(cfg.out, best_model, meta)
    cfg.out.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    plot_curves(history, cfg.out.with_name(cfg.out.stem + "_curves.png"))
    return meta


def _meta(cfg: TrainConfig, recipe: dict[str, Any], data_desc: dict[str, Any],
          best: dict[str, Any], history: list[dict[str, float]], model: Any, t_start: float
          ) -> dict[str, Any]:
    import torch

    from colonypick.services.vision.model import count_parameters

    return {
        "model_name": cfg.extra_meta.get("model_name", f"unet-b{cfg.base}d{cfg.depth}" + (
            f"s{cfg.s2d}" if cfg.s2d > 1 else "") + (
            f"c{cfg.max_channels}" if cfg.max_channels else "")),
        "input_size": list(cfg.input_size),
        "parameters": count_parameters(model),
        "recipe": recipe,
        "data": data_desc,
        "metrics": {"best": best, "history": history},
        "train_time_s": time.time() - t_start,
        "torch": torch.__version__,
        "host": platform.node(),
        **{k: v for k, v in cfg.extra_meta.items() if k != "model_name"},
    }


def _scores(model: Any, ds: SegDataset, device: str) -> dict[str, list[float]]:
    """BCE loss, IoU and Dice of each image of `ds` (whole images, batch 1)."""
    import torch

    was_training = model.training
    model.eval()
    out: dict[str, list[float]] = {"loss": [], "iou": [], "dice": []}
    bce = torch.nn.BCEWithLogitsLoss()
    with torch.inference_mode():
        for i in range(len(ds)):
            x, y = ds[i]
            logits = model(x[None].to(device))
            out["loss"].append(float(bce(logits, y[None].to(device))))
            pred = (logits[0, 0] > 0).cpu().numpy()
            iou, dice, _ = mask_scores(pred, y[0].numpy() > 0.5)
            out["iou"].append(iou)
            out["dice"].append(dice)
    model.train(was_training)
    return out


def evaluate_masks(model: Any, ds: SegDataset, device: str) -> dict[str, float]:
    """Mean val loss (BCE), IoU and Dice over the images of `ds` (whole images, batch 1)."""
    s = _scores(model, ds, device)
    return {"val_loss": float(np.mean(s["loss"])), "val_iou": float(np.mean(s["iou"])),
            "val_dice": float(np.mean(s["dice"]))}


def plot_curves(history: list[dict[str, float]], path: Path) -> None:
    """Write a PNG of train/val loss and val IoU/Dice per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(ep, [h["train_loss"] for h in history], label="train loss (BCE+Dice)")
    a.plot(ep, [h["val_loss"] for h in history], label="val loss (BCE)")
    a.set_xlabel("epoch")
    a.set_yscale("log")
    a.legend()
    b.plot(ep, [h["val_iou"] for h in history], label="val IoU")
    b.plot(ep, [h["val_dice"] for h in history], label="val Dice")
    b.set_xlabel("epoch")
    b.set_ylim(0, 1)
    b.legend()
    b.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def one_cycle_lr(max_lr: float, frac: float, pct_start: float = 0.1) -> float:
    """Learning rate at fraction `frac` (0-1) of a run (torch's OneCycleLR shape).

    Linear warm-up from max_lr/25 over `pct_start`, then cosine annealing to max_lr/1e4.
    """
    lo, end = max_lr / 25, max_lr / 1e4
    if frac < pct_start:
        return lo + (max_lr - lo) * frac / pct_start
    t = (frac - pct_start) / (1 - pct_start)
    return end + (max_lr - end) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def estimate_epoch_batches(n_pairs: int, factor: int, batch: int) -> int:
    """Batches per epoch for `n_pairs` training images expanded x`factor`."""
    return math.ceil(n_pairs * factor / batch)
