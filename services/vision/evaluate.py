"""Evaluation of the segmenter on folders of images: masks, instances, counts, boxes, latency.

Colony-level matching (instances): a predicted colony matches a ground-truth colony when its
pick point lies inside that ground-truth instance; each ground truth matches at most one
prediction (the nearest to its centroid). Ground-truth colonies smaller than `min_gt_area_px`
are "don't care": missing them is no error, and a prediction on one is neither a hit nor a false
positive. Box labels (YOLO tiles): a prediction matches a box when its pick point falls inside
the box grown by `box_tol_px` on every side; one-to-one by Hungarian assignment on the distance to
the box centre.
"""

from __future__ import annotations

import csv
import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.data import list_images, read_yolo_boxes
from colonypick.services.vision.inference import NoDishError, Segmenter
from colonypick.services.vision.postprocess import PostConfig, overlay
from colonypick.services.vision.preprocess import decode_image
from colonypick.services.vision.train import mask_scores

logger = logging.getLogger(__name__)

KEYS = ("iou", "dice", "pixel_accuracy", "precision", "recall", "f1", "count_mape",
        "latency_ms_median", "latency_ms_p95", "n_images")


@dataclass
class Tally:
    """Running colony-level counts."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    errors_px: list[float] = field(default_factory=list)

    def prf(self) -> tuple[float | None, float | None, float | None]:
        """(precision, recall, F1); None where undefined (no predictions / no ground truth)."""
        p = self.tp / (self.tp + self.fp) if self.tp + self.fp else None
        r = self.tp / (self.tp + self.fn) if self.tp + self.fn else None
        f = 2 * p * r / (p + r) if p is not None and r is not None and p + r > 0 else (
            0.0 if p is not None and r is not None else None)
        return p, r, f


def match_instances(colonies: list[ColonyProps], gt_labels: np.ndarray, min_gt_area_px: float
                    ) -> tuple[int, int, int, list[float]]:
    """(tp, fp, fn, pick-to-centroid errors [px]) of predictions against GT labels (H, W)."""
    n_gt = int(gt_labels.max())
    areas = np.bincount(gt_labels.ravel(), minlength=n_gt + 1)
    h, w = gt_labels.shape
    ys, xs = np.indices(gt_labels.shape) if n_gt else (None, None)
    cents: dict[int, tuple[float, float]] = {}
    if n_gt:
        sx = np.bincount(gt_labels.ravel(), weights=xs.ravel(), minlength=n_gt + 1)  # type: ignore[union-attr]
        sy = np.bincount(gt_labels.ravel(), weights=ys.ravel(), minlength=n_gt + 1)  # type: ignore[union-attr]
        for g in range(1, n_gt + 1):
            if areas[g]:
                cents[g] = (sx[g] / areas[g], sy[g] / areas[g])
    claims: dict[int, list[tuple[float, int]]] = {}
    fp = 0
    for i, c in enumerate(colonies):
        u, v = round(c.pick[0]), round(c.pick[1])
        g = int(gt_labels[min(max(v, 0), h - 1), min(max(u, 0), w - 1)])
        if g == 0:
            if c.area_px >= min_gt_area_px:
                fp += 1
            continue
        gx, gy = cents[g]
        claims.setdefault(g, []).append((float(np.hypot(c.pick[0] - gx, c.pick[1] - gy)), i))
    tp = 0
    errors = []
    for g, lst in claims.items():
        if areas[g] < min_gt_area_px:
            continue  # don't care
        lst.sort()
        tp += 1
        errors.append(lst[0][0])
        fp += len(lst) - 1  # extra predictions in one colony: over-segmentation
    counted = {g for g in cents if areas[g] >= min_gt_area_px}
    fn = len(counted - set(claims))
    return tp, fp, fn, errors


def match_boxes(colonies: list[ColonyProps], boxes: np.ndarray, tol_px: float
                ) -> tuple[int, int, int, list[float]]:
    """(tp, fp, fn, pick-to-box-centre errors [px]) against boxes (N, 4) (cx, cy, bw, bh) [px]."""
    from scipy.optimize import linear_sum_assignment

    n_p, n_b = len(colonies), len(boxes)
    if n_p == 0 or n_b == 0:
        return 0, n_p, n_b, []
    picks = np.array([c.pick for c in colonies], np.float64)
    dx = np.abs(picks[:, None, 0] - boxes[None, :, 0])
    dy = np.abs(picks[:, None, 1] - boxes[None, :, 1])
    inside = (dx <= boxes[None, :, 2] / 2 + tol_px) & (dy <= boxes[None, :, 3] / 2 + tol_px)
    dist = np.hypot(dx, dy)
    cost = np.where(inside, dist, 1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < 1e6
    tp = int(ok.sum())
    return tp, n_p - tp, n_b - tp, [float(v) for v in dist[rows[ok], cols[ok]]]


def read_counts(path: Path) -> dict[str, int]:
    """A CSV of `file,count` (header optional) -> {stem: count}."""
    out: dict[str, int] = {}
    with open(path, newline="") as fh:
        for row in csv.reader(fh):
            if len(row) < 2:
                continue
            try:
                out[Path(row[0].strip()).stem] = int(float(row[1]))
            except ValueError:
                continue  # header
    return out


def evaluate(segmenter: Segmenter, images: Path, cfg: PostConfig, *, masks: Path | None = None,
             instances: Path | None = None, counts: Path | None = None,
             labels: Path | None = None, dish_mode: str = "required",
             overlays: Path | None = None, min_gt_area_px: float = 12.0, box_tol_px: float = 1.0,
             limit: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Evaluate on every image of `images`; returns the figures (keys in :data:`KEYS` + extras).

    masks: PNGs with the images' stems (255 = colony): IoU, Dice, pixel accuracy (means over
    images) and, from their connected components or from `instances` (uint16 labels), colony
    precision/recall/F1. labels: YOLO box txt files instead (tiles). counts: CSV file,count
    -> count_mape [%]. Latency: decode + model + post-processing per image [ms].
    """
    files = list_images(images)[:limit] if limit else list_images(images)
    want_counts = read_counts(counts) if counts else None
    ious, dices, accs, lat, apes = [], [], [], [], []
    tally = Tally()
    n_no_dish = 0
    if overlays:
        overlays.mkdir(parents=True, exist_ok=True)
    it: Iterable[Path] = files
    if progress:
        from tqdm import tqdm

        it = tqdm(files, desc="eval", unit="img", leave=False)
    for f in it:
        blob = f.read_bytes()
        t0 = time.perf_counter()
        img = decode_image(blob, max_pixels=None, max_bytes=None)  # a local file
        try:
            seg = segmenter.segment(img, cfg, dish_mode)
        except NoDishError:
            n_no_dish += 1
            seg = segmenter.segment(img, cfg, "off")
            seg.result.colonies = []
            seg.result.labels[:] = 0
        lat.append(1000 * (time.perf_counter() - t0))
        pred = seg.result.labels > 0
        cols = seg.result.colonies
        if masks is not None:
            gt = cv2.imread(str(masks / f"{f.stem}.png"), cv2.IMREAD_GRAYSCALE)
            if gt is None:
                raise FileNotFoundError(f"no mask {f.stem}.png in {masks}")
            gt_bin = gt > 127
            iou, dice, acc = mask_scores(pred, gt_bin)
            ious.append(iou)
            dices.append(dice)
            accs.append(acc)
            gl = None
            if instances is not None and (instances / f"{f.stem}.png").is_file():
                gl = cv2.imread(str(instances / f"{f.stem}.png"), cv2.IMREAD_UNCHANGED)
            if gl is None:
                gl = cv2.connectedComponents(gt_bin.astype(np.uint8), connectivity=8)[1]
            tp, fp, fn, err = match_instances(cols, gl.astype(np.int32), min_gt_area_px)
            tally.tp += tp
            tally.fp += fp
            tally.fn += fn
            tally.errors_px += err
        elif labels is not None:
            boxes = read_yolo_boxes(labels / f"{f.stem}.txt", img.shape[1], img.shape[0]) \
                if (labels / f"{f.stem}.txt").is_file() else np.zeros((0, 4))
            tp, fp, fn, err = match_boxes(cols, boxes, box_tol_px)
            tally.tp += tp
            tally.fp += fp
            tally.fn += fn
            tally.errors_px += err
        if want_counts is not None and f.stem in want_counts:
            true = want_counts[f.stem]
            apes.append(abs(len(cols) - true) / max(true, 1) * 100.0)
        if overlays:
            ov = overlay(img, seg.result, seg.dish)
            cv2.imwrite(str(overlays / f"{f.stem}.png"), cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
    p, r, f1 = tally.prf() if (masks is not None or labels is not None) else (None, None, None)
    out: dict[str, Any] = {
        "iou": float(np.mean(ious)) if ious else None,
        "dice": float(np.mean(dices)) if dices else None,
        "pixel_accuracy": float(np.mean(accs)) if accs else None,
        "precision": p,
        "recall": r,
        "f1": f1,
        "count_mape": float(np.mean(apes)) if apes else None,
        "latency_ms_median": float(np.median(lat)) if lat else None,
        "latency_ms_p95": float(np.percentile(lat, 95)) if lat else None,
        "n_images": len(files),
        "tp": tally.tp,
        "fp": tally.fp,
        "fn": tally.fn,
        "pick_error_px_median": float(np.median(tally.errors_px)) if tally.errors_px else None,
        "n_no_dish": n_no_dish,
        "dish_mode": dish_mode,
        "model": segmenter.name,
        "backend": segmenter.backend,
    }
    return out
