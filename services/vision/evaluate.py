"""Evaluation of the segmenter on folders of images: masks, instances, counts, boxes, latency.

Colony-level matching (instances): a predicted colony matches a ground-truth colony when its
pick point lies inside that ground-truth instance; each ground truth matches at most one
prediction (the nearest to its centroid). Ground-truth colonies smaller than `min_gt_area_px`
are "don't care": missing them is no error, and a prediction on one is neither a hit nor a false
positive. Box labels (YOLO tiles): a prediction matches a box when its pick point falls inside
the box grown by `box_tol_px` on every side; one-to-one by Hungarian assignment on the distance to
the box centre.

These are the lenient figures (`precision`, `recall`, `f1`). Beside them, figures that hide
nothing: `strict_*` (a prediction matches a ground-truth colony when their masks overlap with
IoU >= 0.5, one to one, greedy by IoU, every colony counted whatever its size; boxes: the
prediction's bounding box against the label box, IoU >= 0.5) and `recall_all` (the lenient pick
point rule over all true colonies, the small ones included). Plates without a true colony are
reported apart (`empty_*`: false colonies and false pixels per empty plate) and left out of the
IoU means. Counts: the plate's count (:mod:`.count`, clusters counted by area) against the labels
(`--counts` CSV, else the number of label instances or boxes): `count_mae` [colonies] and
`count_mape` [%] over the plates with a true colony (`n_counted`); a plate whose true count is 0
has no percentage and is left out of both: what was counted there is summed apart
(`empty_count_false`, over `n_empty_counted` plates).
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
from colonypick.services.vision.count import read_plate
from colonypick.services.vision.data import list_images, read_yolo_boxes
from colonypick.services.vision.inference import NoDishError, Segmenter
from colonypick.services.vision.postprocess import PostConfig, overlay
from colonypick.services.vision.train import mask_scores

logger = logging.getLogger(__name__)

KEYS = ("iou", "dice", "pixel_accuracy", "precision", "recall", "f1", "count_mape",
        "latency_ms_median", "latency_ms_p95", "n_images", "strict_precision", "strict_recall",
        "strict_f1", "recall_all", "count_mae", "n_empty", "empty_false_colonies",
        "empty_false_px")

FIGURES = {
    "precision/recall/f1": "lenient: pick point inside a true colony; true colonies under "
                           "--min-gt-area and small false detections are don't-care",
    "strict_precision/strict_recall/strict_f1": "strict: mask IoU >= 0.5 one to one (boxes: "
                                                "bounding-box IoU >= 0.5), every colony counts",
    "recall_all": "lenient pick-point rule over all true colonies, the small ones included",
    "iou/dice/pixel_accuracy": "means over plates with a true colony, --ignore pixels left out",
    "empty_*": "per plate without a true colony: false colonies and false colony pixels",
    "count_mae/count_mape": "|counted - labelled| per plate [colonies] / [% of labelled]; "
                            "counted = instances, unsplit clusters by area (vision count); "
                            "plates with a true count of 0 left out (n_counted)",
    "empty_count_false": "colonies counted on plates whose true count is 0, summed "
                         "(n_empty_counted plates)",
}
"""What each figure of :func:`evaluate` is: printed with them, so none is mistaken for another."""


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


def match_strict(pred_labels: np.ndarray, gt_labels: np.ndarray, min_iou: float = 0.5,
                 valid: np.ndarray | None = None) -> tuple[int, int, int]:
    """(tp, fp, fn) of predicted against true instances by mask IoU >= `min_iou`, one to one.

    pred_labels, gt_labels: (H, W) int instance labels (0 = background). Pairs are taken greedily
    in order of falling IoU. valid: (H, W) bool, pixels outside it are left out (an ignore band);
    an instance with no pixel left is not counted at all.
    """
    p = pred_labels.astype(np.int64).ravel()
    g = gt_labels.astype(np.int64).ravel()
    if valid is not None:
        keep = valid.ravel()
        p, g = p[keep], g[keep]
    p_ids = np.unique(p[p > 0])
    g_ids = np.unique(g[g > 0])
    n_p, n_g = len(p_ids), len(g_ids)
    if n_p == 0 or n_g == 0:
        return 0, n_p, n_g
    pi = np.searchsorted(p_ids, p)  # compact indices (valid where p > 0)
    gi = np.searchsorted(g_ids, g)
    both = (p > 0) & (g > 0)
    inter = np.bincount(pi[both] * n_g + gi[both], minlength=n_p * n_g).reshape(n_p, n_g)
    a_p = np.bincount(pi[p > 0], minlength=n_p)
    a_g = np.bincount(gi[g > 0], minlength=n_g)
    rows, cols = np.nonzero(inter)
    ious = inter[rows, cols] / (a_p[rows] + a_g[cols] - inter[rows, cols])
    used_p: set[int] = set()
    used_g: set[int] = set()
    tp = 0
    for k in np.argsort(-ious, kind="stable"):
        if ious[k] < min_iou:
            break
        r, c = int(rows[k]), int(cols[k])
        if r in used_p or c in used_g:
            continue
        used_p.add(r)
        used_g.add(c)
        tp += 1
    return tp, n_p - tp, n_g - tp


def match_boxes_strict(colonies: list[ColonyProps], boxes: np.ndarray, min_iou: float = 0.5
                       ) -> tuple[int, int, int]:
    """(tp, fp, fn): colonies' bounding boxes against label boxes (N, 4) (cx, cy, bw, bh) [px].

    A match needs box IoU >= `min_iou`; one to one, greedy by IoU.
    """
    n_p, n_b = len(colonies), len(boxes)
    if n_p == 0 or n_b == 0:
        return 0, n_p, n_b
    pb = np.array([c.bbox for c in colonies], np.float64)  # x, y, w, h
    px0, py0, px1, py1 = pb[:, 0], pb[:, 1], pb[:, 0] + pb[:, 2], pb[:, 1] + pb[:, 3]
    bx0, by0 = boxes[:, 0] - boxes[:, 2] / 2, boxes[:, 1] - boxes[:, 3] / 2
    bx1, by1 = boxes[:, 0] + boxes[:, 2] / 2, boxes[:, 1] + boxes[:, 3] / 2
    iw = np.clip(np.minimum(px1[:, None], bx1[None]) - np.maximum(px0[:, None], bx0[None]), 0,
                 None)
    ih = np.clip(np.minimum(py1[:, None], by1[None]) - np.maximum(py0[:, None], by0[None]), 0,
                 None)
    inter = iw * ih
    union = (pb[:, 2] * pb[:, 3])[:, None] + (boxes[:, 2] * boxes[:, 3])[None] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)
    order = np.argsort(-iou, axis=None, kind="stable")
    used_p: set[int] = set()
    used_b: set[int] = set()
    for k in order:
        r, c = divmod(int(k), n_b)
        if iou[r, c] < min_iou:
            break
        if r in used_p or c in used_b:
            continue
        used_p.add(r)
        used_b.add(c)
    tp = len(used_p)
    return tp, n_p - tp, n_b - tp


def _read_ignore(ignore: Path, stem: str, shape: tuple[int, int]) -> np.ndarray | None:
    """The ignore mask (H, W) bool of an image: `<stem>_ignore.png` or `<stem>.png` in `ignore`."""
    for name in (f"{stem}_ignore.png", f"{stem}.png"):
        f = ignore / name
        if f.is_file():
            m = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != shape:
                raise ValueError(f"ignore mask {f} is unreadable or not {shape[::-1]}")
            return np.asarray(m > 127)
    return None


ROW_FIELDS = ("file", "n_true", "count", "found", "count_error", "iou", "dice", "tp", "fp", "fn",
              "strict_tp", "strict_fp", "strict_fn", "all_tp", "all_fn", "empty", "false_px",
              "latency_ms")
"""The columns of the per-image CSV of :func:`evaluate` (`csv_out`)."""


def _prf(tp: int, fp: int, fn: int) -> tuple[float | None, float | None, float | None]:
    return Tally(tp, fp, fn).prf()


def evaluate(segmenter: Segmenter, images: Path, cfg: PostConfig, *, masks: Path | None = None,
             instances: Path | None = None, counts: Path | str | None = None,
             labels: Path | None = None, dish_mode: str = "required",
             overlays: Path | None = None, min_gt_area_px: float = 12.0, box_tol_px: float = 1.0,
             limit: int | None = None, progress: bool = False, ignore: Path | None = None,
             csv_out: Path | None = None) -> dict[str, Any]:
    """Evaluate on every image of `images`; returns the figures (keys in :data:`KEYS` + extras).

    masks: PNGs with the images' stems (255 = colony): IoU, Dice, pixel accuracy (means over
    plates with a true colony) and, from their connected components or from `instances` (uint16
    labels), colony precision/recall/F1, lenient and strict (see the module docstring and
    :data:`FIGURES`). labels: YOLO box txt files instead (tiles). ignore: a folder of
    `<stem>_ignore.png` masks (255 = leave out of the pixel figures and the strict matching).
    counts: a CSV file,count, or "labels" (the number of label instances or boxes) -> count_mae
    and count_mape [%]. csv_out: one row per image (:data:`ROW_FIELDS`). Latency: decode + model
    + post-processing per image [ms].
    """
    from colonypick.services.vision.count import count_colonies

    files = list_images(images)[:limit] if limit else list_images(images)
    from_labels = counts == "labels"
    want_counts = read_counts(Path(counts)) if counts and not from_labels else None
    ious, dices, accs, lat, apes, aes, apes_found = [], [], [], [], [], [], []
    tally, strict, every = Tally(), Tally(), Tally()
    empty_fp: list[int] = []
    empty_px: list[int] = []
    empty_count_false = n_empty_counted = 0
    rows: list[dict[str, Any]] = []
    n_no_dish = 0
    if overlays:
        overlays.mkdir(parents=True, exist_ok=True)
    it: Iterable[Path] = files
    if progress:
        from tqdm import tqdm

        it = tqdm(files, desc="eval", unit="img", leave=False)
    for f in it:
        t0 = time.perf_counter()
        img = read_plate(f)  # a local file, grayscale allowed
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
        row: dict[str, Any] = {"file": f.name, "found": len(cols), "latency_ms": lat[-1]}
        n_true: int | None = None
        if masks is not None:
            gt = cv2.imread(str(masks / f"{f.stem}.png"), cv2.IMREAD_GRAYSCALE)
            if gt is None:
                raise FileNotFoundError(f"no mask {f.stem}.png in {masks}")
            gt_bin = gt > 127
            ign = _read_ignore(ignore, f.stem, gt_bin.shape) if ignore is not None else None
            gl = None
            if instances is not None and (instances / f"{f.stem}.png").is_file():
                gl = cv2.imread(str(instances / f"{f.stem}.png"), cv2.IMREAD_UNCHANGED)
            if gl is None:
                gl = cv2.connectedComponents(gt_bin.astype(np.uint8), connectivity=8)[1]
            gl = gl.astype(np.int32)
            n_true = len(np.unique(gl[gl > 0]))
            if not gt_bin.any():  # an empty plate: what was found there, apart
                row["empty"] = 1
                empty_fp.append(len(cols))
                empty_px.append(int(pred.sum()))
                row["false_px"] = empty_px[-1]
            else:
                vp, vg = (pred, gt_bin) if ign is None else (pred[~ign], gt_bin[~ign])
                iou, dice, acc = mask_scores(vp, vg)
                ious.append(iou)
                dices.append(dice)
                accs.append(acc)
                row.update(iou=iou, dice=dice, empty=0)
            tp, fp, fn, err = match_instances(cols, gl, min_gt_area_px)
            tally.tp += tp
            tally.fp += fp
            tally.fn += fn
            tally.errors_px += err
            stp, sfp, sfn = match_strict(seg.result.labels, gl,
                                         valid=None if ign is None else ~ign)
            atp, _afp, afn, _ = match_instances(cols, gl, 0.0)
            row.update(tp=tp, fp=fp, fn=fn, strict_tp=stp, strict_fp=sfp, strict_fn=sfn,
                       all_tp=atp, all_fn=afn)
        elif labels is not None:
            boxes = read_yolo_boxes(labels / f"{f.stem}.txt", img.shape[1], img.shape[0]) \
                if (labels / f"{f.stem}.txt").is_file() else np.zeros((0, 4))
            n_true = len(boxes)
            tp, fp, fn, err = match_boxes(cols, boxes, box_tol_px)
            tally.errors_px += err
            stp, sfp, sfn = match_boxes_strict(cols, boxes)
            atp, afn = tp, fn  # boxes carry no size rule: every box counts already
            row.update(tp=tp, fp=fp, fn=fn, strict_tp=stp, strict_fp=sfp, strict_fn=sfn,
                       all_tp=atp, all_fn=afn)
            if n_true == 0:
                row["empty"] = 1
                empty_fp.append(len(cols))
                empty_px.append(int(pred.sum()))
                row["false_px"] = empty_px[-1]
        if masks is not None or labels is not None:
            if labels is not None:
                tally.tp += tp
                tally.fp += fp
                tally.fn += fn
            strict.tp += stp
            strict.fp += sfp
            strict.fn += sfn
            every.tp += atp
            every.fn += afn
        count = count_colonies(cols, cfg.min_circularity)
        row["count"] = count.total
        true = want_counts.get(f.stem) if want_counts is not None else (
            n_true if from_labels else None)
        if true is not None and true == 0:  # an empty plate: no percentage, counted apart
            row["n_true"] = 0
            row["count_error"] = count.total
            empty_count_false += count.total
            n_empty_counted += 1
        elif true is not None:
            row["n_true"] = true
            row["count_error"] = count.total - true
            aes.append(abs(count.total - true))
            apes.append(abs(count.total - true) / true * 100.0)
            apes_found.append(abs(len(cols) - true) / true * 100.0)
        elif n_true is not None:
            row["n_true"] = n_true
        rows.append(row)
        if overlays:
            from colonypick.services.vision.count import count_overlay

            ov = count_overlay(overlay(img, seg.result, seg.dish), cols, count)
            cv2.imwrite(str(overlays / f"{f.stem}.png"), cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
    graded = masks is not None or labels is not None
    p, r, f1 = tally.prf() if graded else (None, None, None)
    sp, sr, sf = strict.prf() if graded else (None, None, None)
    out: dict[str, Any] = {
        "iou": float(np.mean(ious)) if ious else None,
        "dice": float(np.mean(dices)) if dices else None,
        "pixel_accuracy": float(np.mean(accs)) if accs else None,
        "precision": p,
        "recall": r,
        "f1": f1,
        "strict_precision": sp,
        "strict_recall": sr,
        "strict_f1": sf,
        "recall_all": every.prf()[1] if graded else None,
        "count_mae": float(np.mean(aes)) if aes else None,
        "count_mape": float(np.mean(apes)) if apes else None,
        "count_mape_instances": float(np.mean(apes_found)) if apes_found else None,
        "n_counted": len(aes),
        "n_empty_counted": n_empty_counted,
        "empty_count_false": empty_count_false,
        "latency_ms_median": float(np.median(lat)) if lat else None,
        "latency_ms_p95": float(np.percentile(lat, 95)) if lat else None,
        "n_images": len(files),
        "n_empty": len(empty_fp),
        "empty_false_colonies": float(np.mean(empty_fp)) if empty_fp else None,
        "empty_false_px": float(np.mean(empty_px)) if empty_px else None,
        "tp": tally.tp,
        "fp": tally.fp,
        "fn": tally.fn,
        "strict_tp": strict.tp,
        "strict_fp": strict.fp,
        "strict_fn": strict.fn,
        "pick_error_px_median": float(np.median(tally.errors_px)) if tally.errors_px else None,
        "n_no_dish": n_no_dish,
        "dish_mode": dish_mode,
        "model": segmenter.name,
        "backend": segmenter.backend,
    }
    if csv_out is not None:
        Path(csv_out).parent.mkdir(parents=True, exist_ok=True)
        with open(csv_out, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=ROW_FIELDS, extrasaction="ignore")
            w.writeheader()
            for row in rows:
                w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v)
                            for k, v in row.items()})
    return out
