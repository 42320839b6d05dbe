"""`colonypick vision synth|train|eval|segment|count|labelme`: the vision commands.

Heavy packages (torch, cv2) are imported inside the command functions so `colonypick --help`
stays fast.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from colonypick.services.common.exitcodes import USAGE, ExitCode
from colonypick.services.common.output import print_json
from colonypick.services.common.select import SELECT_HELP, selection_arg
from colonypick.services.vision.defaults import (
    BACKENDS,
    INPUT_HEADROOM,
    RECIPE_CROP_PX,
    RECIPE_INPUT_SIZE,
    RENDER_SIZE,
)

logger = logging.getLogger(__name__)


def _size(text: str) -> tuple[int, int]:
    """Parse `WxH` (e.g. 640x480) or a single number N (NxN)."""
    parts = text.lower().split("x")
    try:
        if len(parts) == 1:
            return int(parts[0]), int(parts[0])
        w, h = int(parts[0]), int(parts[1])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from exc
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError("sizes must be positive")
    return w, h


def _headroom(text: str) -> float:
    """Parse a headroom: a number >= 1 (how far a large frame is spared shrinking)."""
    from colonypick.services.vision.preprocess import check_headroom

    try:
        return check_headroom(float(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"headroom must be a number >= 1, got {text!r}") from exc


def _post_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", default=None, help="checkpoint .pt (default: shipped weights)")
    p.add_argument("--backend", choices=list(BACKENDS), default="auto")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for the network")
    p.add_argument("--headroom", type=_headroom, default=None,
                   help="a frame larger than the model's input is shrunk only to fit this "
                        "multiple of it (default 2: a 1280x960 frame runs whole through the "
                        "640x480 model; 1: to the input size, faster)")
    p.add_argument("--strategy", choices=["inscribed", "centroid"], default="inscribed",
                   help="pick point strategy")
    p.add_argument("--dish", choices=["required", "auto", "off"], default="auto",
                   help="dish handling: required (error without one), auto, off (whole image)")
    p.add_argument("--threshold", type=float, default=0.5, help="mask probability threshold")
    p.add_argument("--min-area", type=float, default=12.0, help="smallest pickable colony [px^2]")
    p.add_argument("--max-area", type=float, default=None, help="largest pickable colony [px^2]")
    p.add_argument("--min-circularity", type=float, default=0.55)
    p.add_argument("--min-pick-score", type=float, default=0.8,
                   help="colonies scoring below this are found but not pickable")
    p.add_argument("--isolation", type=float, default=6.0,
                   help="edge-to-edge distance to a neighbour below which it is unpickable [px]")


def _post_config(args: argparse.Namespace) -> Any:
    from colonypick.services.vision.postprocess import PostConfig

    return PostConfig(threshold=args.threshold, strategy=args.strategy,
                      min_area_px=args.min_area, max_area_px=args.max_area,
                      min_circularity=args.min_circularity, isolation_px=args.isolation,
                      min_pick_score=args.min_pick_score)


def _usage_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the counting flags and input paths; None when nothing.

    Checked before the model loads, so a typo is a usage error at once, not a traceback after
    segmenting.
    """
    circ = getattr(args, "min_circularity", None)
    if circ is not None and not 0 <= circ <= 1:
        return f"--min-circularity must be in [0, 1], got {circ:g}"
    factor = getattr(args, "cluster_factor", None)
    if factor is not None and not factor >= 1:
        return f"--cluster-factor must be >= 1, got {factor:g}"
    counts = getattr(args, "counts", None)
    if counts not in (None, "labels") and not Path(counts).is_file():
        return f"--counts {counts}: no such file"
    for flag in ("images", "masks", "instances", "ignore", "labels"):
        value = getattr(args, flag, None) if args.func is cmd_eval else None
        if value is not None and not Path(value).is_dir():
            return f"--{flag} {value}: no such folder"
    return None


def _segmenter(args: argparse.Namespace) -> Any:
    from colonypick.services.vision.inference import Segmenter

    return Segmenter(Path(args.weights) if args.weights else None, backend=args.backend,
                     threads=args.threads,
                     headroom=INPUT_HEADROOM if args.headroom is None else args.headroom)


def cmd_synth(args: argparse.Namespace) -> int:
    """Write synthetic plates (images, masks, instances) to --out."""
    from tqdm import tqdm

    from colonypick.services.vision.synth import generate

    with tqdm(total=args.n, desc="synth", unit="img") as bar:
        def progress(done: int) -> None:
            bar.update(done - bar.n)

        generate(Path(args.out), args.n, args.seed, args.size, workers=args.workers,
                 progress=progress)
    print(f"wrote {args.n} plates to {args.out}")
    return ExitCode.OK


def _label_names(args: argparse.Namespace) -> dict[str, Any]:
    """The Labelme label names of --colony-label / --ignore-label (defaults where not given)."""
    from colonypick.services.vision.data import COLONY_LABELS, IGNORE_LABELS

    return {"colony_labels": tuple(getattr(args, "colony_label", None) or COLONY_LABELS),
            "ignore_labels": tuple(getattr(args, "ignore_label", None) or IGNORE_LABELS)}


def _pairs_from_args(folders: list[str] | None, yolo: list[str] | None,
                     labelme: list[str] | None, tmp: Path,
                     names: dict[str, Any] | None = None) -> list[Any]:
    from colonypick.services.vision.data import import_labelme, mask_folder_pairs, yolo_pairs

    pairs = []
    for d in folders or []:
        pairs += mask_folder_pairs(Path(d) / "images", Path(d) / "masks")
    for d in yolo or []:
        pairs += yolo_pairs(Path(d) / "images", Path(d) / "labels")
    for i, d in enumerate(labelme or []):
        out = tmp / f"labelme{i}"
        import_labelme(Path(d), out, **(names or {}))
        pairs += mask_folder_pairs(out / "images", out / "masks")
    return pairs


def cmd_train(args: argparse.Namespace) -> int:
    """Train the U-Net on the given data and save the best checkpoint to --out."""
    import tempfile

    from colonypick.services.vision.train import TrainConfig, train

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    with tempfile.TemporaryDirectory(prefix="colonypick-train-") as tmp:
        tmp_p = Path(tmp)
        if args.synth:
            from colonypick.services.vision.synth import generate

            generate(tmp_p / "synth", args.synth, args.synth_seed, workers=args.workers)
            args.data = [*(args.data or []), str(tmp_p / "synth")]
        from colonypick.services.vision.data import LabelmeError

        try:
            pairs = _pairs_from_args(args.data, args.yolo, args.labelme, tmp_p,
                                     _label_names(args))
        except LabelmeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return USAGE
        val = None
        if args.val_data or args.val_yolo:
            val = _pairs_from_args(args.val_data, args.val_yolo, None, tmp_p)
        if not pairs:
            print("error: no training data (give --data, --yolo, --labelme or --synth)",
                  file=sys.stderr)
            return USAGE
        cfg = TrainConfig(
            train_pairs=pairs, val_pairs=val, out=Path(args.out), epochs=args.epochs,
            batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
            dice_weight=args.dice_weight, dice_per_image=args.dice_per_image,
            augment_factor=args.augment, input_size=args.input_size,
            crop=None if args.crop == 0 else (args.crop, args.crop), base=args.base,
            depth=args.depth, s2d=args.s2d, max_channels=args.max_channels, focus=args.focus,
            val_fraction=args.val_fraction, seed=args.seed,
            device=args.device, threads=args.threads, max_minutes=args.max_minutes,
            zoom=args.zoom, ink=args.ink, gap=args.gap, pos_weight=args.pos_weight,
            tile_repeat=args.tile_repeat, hard=args.hard, hard_repeat=args.hard_repeat,
            loader_workers=args.loader_workers,
            init=Path(args.init) if args.init else None,
            extra_meta={"command": "colonypick vision " + " ".join(sys.argv[2:])
                        if len(sys.argv) > 2 else "train"},
        )
        meta = train(cfg)
    best = meta["metrics"]["best"]
    print(f"best epoch {best['epoch']}: val IoU {best['val_iou']:.4f} Dice "
          f"{best['val_dice']:.4f}; saved {args.out}")
    if args.json:
        print_json({"val_iou": best["val_iou"], "val_dice": best["val_dice"],
                    "epoch": best["epoch"], "train_time_s": meta["train_time_s"],
                    "out": str(args.out)})
    return ExitCode.OK


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate on a folder of images; prints figures (JSON last with --json)."""
    from colonypick.services.vision.evaluate import FIGURES, evaluate

    if args.counts == "labels" and not (args.masks or args.labels):
        print("error: --counts without a CSV counts the label instances: give --masks or "
              "--labels (or --counts FILE.csv)", file=sys.stderr)
        return USAGE
    problem = _usage_problem(args)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return USAGE
    seg = _segmenter(args)
    res = evaluate(seg, Path(args.images), _post_config(args),
                   masks=Path(args.masks) if args.masks else None,
                   instances=Path(args.instances) if args.instances else None,
                   counts=args.counts,
                   ignore=Path(args.ignore) if args.ignore else None,
                   csv_out=Path(args.csv) if args.csv else None,
                   labels=Path(args.labels) if args.labels else None,
                   dish_mode=args.dish, overlays=Path(args.overlays) if args.overlays else None,
                   min_gt_area_px=args.min_gt_area, box_tol_px=args.box_tol,
                   limit=args.limit, progress=not args.json)
    if args.json:
        print_json(res)
    else:
        for k, v in res.items():
            print(f"{k:>22}: {v:.4f}" if isinstance(v, float) else f"{k:>22}: {v}")
        print("which figures are which:")
        for k, v in FIGURES.items():
            print(f"  {k}: {v}")
    return ExitCode.OK


def cmd_segment(args: argparse.Namespace) -> int:
    """Segment one image file; prints the colonies (JSON with --json), optional overlay PNG."""
    import cv2

    from colonypick.services.vision.inference import NoDishError, read_rgb
    from colonypick.services.vision.postprocess import overlay

    seg = _segmenter(args)
    if args.labelme:
        return _segment_labelme(args, seg)
    if Path(args.image).is_dir():
        print(f"error: {args.image} is a folder: a folder is segmented only with --labelme "
              "OUTDIR (or use vision count)", file=sys.stderr)
        return USAGE
    try:
        img = read_rgb(Path(args.image))
    except (OSError, ValueError) as exc:
        print(f"error: {args.image}: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    try:
        out = seg.segment(img, _post_config(args), args.dish)
    except NoDishError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    selection: dict[str, Any] | None = None
    if args.select is not None:
        try:
            selection = _apply_selection(args, out)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return ExitCode.USAGE
    cols = out.result.colonies
    if args.overlay:
        ov = overlay(img, out.result, out.dish)
        cv2.imwrite(args.overlay, cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
    if args.json:
        from colonypick.services.vision.service import to_reply

        reply = to_reply(out, img.shape[1], img.shape[0], seg.name, 0.0)
        if selection is None:
            print_json(reply.model_dump_json())
        else:
            print_json({**reply.model_dump(mode="json"), "selection": selection})
    else:
        print(f"{len(cols)} colonies, {sum(c.pickable for c in cols)} pickable "
              f"({out.model_ms + out.post_ms:.1f} ms)")
        if selection is not None:
            print(f"selection {selection['expression']}: {selection['n_selected']} selected; "
                  f"{selection['mm_per_px']:.4g} mm/px ({selection['scale']})")
        for c in cols:
            print(f"  #{c.id:<4} pick ({c.pick[0]:.1f}, {c.pick[1]:.1f}) area {c.area_px:.0f} px "
                  f"circ {c.circularity:.2f} {'ok' if c.pickable else c.reject_reason}")
    return ExitCode.OK


def _segment_labelme(args: argparse.Namespace, seg: Any) -> int:
    """`vision segment IMAGE|DIR --labelme OUT`: the prediction as Labelme polygons to correct."""
    from colonypick.services.vision.count import read_plate as read_rgb
    from colonypick.services.vision.data import list_images, write_labelme
    from colonypick.services.vision.inference import NoDishError

    src, dst = Path(args.image), Path(args.labelme)
    if src.is_dir():
        files = list_images(src)
        if not files:
            print(f"error: no images in {src}", file=sys.stderr)
            return USAGE
        if dst.suffix.lower() == ".json":
            print("error: a folder of images needs --labelme OUTDIR, not a .json file",
                  file=sys.stderr)
            return USAGE
        jobs = [(f, dst / f"{f.stem}.json") for f in files]
    else:
        if dst.suffix.lower() != ".json":
            dst = dst / f"{src.stem}.json"  # a folder given for one image
        jobs = [(src, dst)]
    cfg, total = _post_config(args), 0
    for f, out in jobs:
        try:
            img = read_rgb(f)
            labels = seg.segment(img, cfg, args.dish).result.labels
        except (OSError, ValueError) as exc:  # NoDishError is a ValueError
            kind = "no dish" if isinstance(exc, NoDishError) else "unreadable"
            print(f"error: {f}: {kind}: {exc}", file=sys.stderr)
            return ExitCode.ERROR
        n = write_labelme(labels, f, out)
        total += n
        print(f"{out}: {n} colonies (image {out.parent / f.name})")
    if len(jobs) > 1:
        print(f"{len(jobs)} images, {total} colonies; open {dst} in Labelme, correct, then "
              f"`colonypick vision train --labelme {dst}`")
    return ExitCode.OK


def cmd_count(args: argparse.Namespace) -> int:
    """Count the colonies of image files (or folders of them): per image and in total."""
    import csv

    import cv2

    from colonypick.services.vision.count import count_colonies, count_overlay
    from colonypick.services.vision.count import read_plate as read_rgb
    from colonypick.services.vision.data import list_images
    from colonypick.services.vision.inference import NoDishError
    from colonypick.services.vision.postprocess import overlay

    problem = _usage_problem(args)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return USAGE
    files: list[Path] = []
    for name in args.images:
        p = Path(name)
        if p.is_dir():
            files += list_images(p)
        elif p.is_file():
            files.append(p)
        else:
            print(f"error: {name}: no such file or folder", file=sys.stderr)
            return USAGE
    if not files:
        print("error: no images to count", file=sys.stderr)
        return USAGE
    seg = _segmenter(args)
    cfg = _post_config(args)
    ov_dir = Path(args.overlay) if args.overlay else None
    if ov_dir:
        ov_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    failed = 0
    for f in files:
        try:
            img = read_rgb(f)
            out = seg.segment(img, cfg, args.dish)
        except (OSError, ValueError) as exc:  # NoDishError is a ValueError
            kind = "no dish" if isinstance(exc, NoDishError) else "unreadable"
            print(f"error: {f}: {kind}: {exc}", file=sys.stderr)
            rows.append({"file": str(f), "count": None, "error": f"{kind}: {exc}"})
            failed += 1
            continue
        c = count_colonies(out.result.colonies, args.min_circularity, args.cluster_factor)
        rows.append({"file": str(f), **c.as_dict(), "ms": out.model_ms + out.post_ms})
        if ov_dir:
            ov = count_overlay(overlay(img, out.result, out.dish), out.result.colonies, c)
            cv2.imwrite(str(ov_dir / f"{f.stem}.png"), cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
        if not args.json:
            extra = (f" ({c.n_found} found, {c.n_clusters} clusters counted by area)"
                     if c.n_clusters else "")
            print(f"{f}: {c.total} colonies{extra}")
    total = sum(r["count"] or 0 for r in rows)
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["file", "count", "found", "clusters",
                                               "cluster_colonies", "median_area_px", "ms",
                                               "error"], extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    if args.json:
        print_json({"images": rows, "total": total, "n_images": len(files), "n_failed": failed,
                    "model": seg.name, "backend": seg.backend})
    else:
        print(f"total: {total} colonies on {len(files) - failed} image(s)"
              + (f"; {failed} failed" if failed else ""))
    return ExitCode.ERROR if failed else ExitCode.OK


DISH_MM = 87.0
"""Inner diameter of a 90 mm Petri dish [mm]: the agar disc the dish finder measures."""


def _apply_selection(args: argparse.Namespace, out: Any) -> dict[str, Any]:
    """Judge every colony of `out` by `--select`; a pickable one that fails becomes unpickable.

    Millimetres from `--mm-per-px`, else from the dish found in the frame: its radius is that of
    the agar disc, `--dish-mm` across (within about 2 % on the simulated plates; the camera model
    at the capture pose, as the orchestrator uses, is better where there is one). Returns the
    `selection` summary of the JSON: expression, mm_per_px, scale, n_selected, and per colony its
    features and verdict.

    Raises:
        ValueError: no scale (no --mm-per-px and no dish found).
    """
    from colonypick.services.common.select import colony_features, parse_selection

    if args.mm_per_px is not None:
        if args.mm_per_px <= 0:
            raise ValueError("--mm-per-px must be positive")
        mm_per_px, scale = float(args.mm_per_px), "--mm-per-px"
    elif out.dish is not None and out.dish.radius_px > 0:
        mm_per_px = args.dish_mm / (2 * out.dish.radius_px)
        scale = f"the dish found in the frame, {args.dish_mm:g} mm across"
    else:
        raise ValueError("--select needs millimetres: no dish was found in the frame; give "
                         "--mm-per-px")
    sel = parse_selection(args.select)
    per: list[dict[str, Any]] = []
    for c in out.result.colonies:
        feats = colony_features(c, mm_per_px)  # a ColonyProps reads as a vision.Colony
        why = sel.explain(feats)
        if why is not None and c.pickable:
            c.pickable, c.reject_reason = False, f"not selected: {why}"
        per.append({"id": c.id, "selected": why is None, "reason": why, "features": feats})
    return {"expression": args.select, "mm_per_px": mm_per_px, "scale": scale,
            "n_selected": sum(p["selected"] for p in per), "colonies": per}


def cmd_quantize(args: argparse.Namespace) -> int:
    """Write the int8 copy of a checkpoint (ONNX Runtime, static QDQ) beside it or to --out."""
    from colonypick.services.vision.data import list_images
    from colonypick.services.vision.preprocess import read_rgb
    from colonypick.services.vision.quantize import quantize
    from colonypick.services.vision.runtime import DEFAULT_WEIGHTS

    extra = [read_rgb(f) for d in args.images or [] for f in list_images(Path(d))]
    res = quantize(Path(args.weights) if args.weights else DEFAULT_WEIGHTS,
                   Path(args.out) if args.out else None, extra, args.n, args.seed)
    if args.json:
        print_json(res)
    else:
        mb = res["bytes"] / 1e6
        print(f"wrote {res['out']} ({mb:.2f} MB; calibration: {res['calibration']})")
    return ExitCode.OK


def cmd_average(args: argparse.Namespace) -> int:
    """Write the weighted mean of checkpoints of one architecture to --out."""
    from colonypick.services.vision.model import average_checkpoints, save_checkpoint

    try:
        model, meta = average_checkpoints([Path(p) for p in args.checkpoints], args.mix)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    meta["command"] = "colonypick vision " + " ".join(sys.argv[2:])
    save_checkpoint(Path(args.out), model, meta)
    print(f"wrote {args.out}: mean of {len(args.checkpoints)} checkpoints "
          f"({', '.join(f'{f:.2f}' for f in (args.mix or []))})")
    return ExitCode.OK


def cmd_labelme(args: argparse.Namespace) -> int:
    """Convert a folder of Labelme JSON files to images/ + masks/ PNGs."""
    from colonypick.services.vision.data import LabelmeError, import_labelme

    try:
        n = import_labelme(Path(args.src), Path(args.out), **_label_names(args))
    except LabelmeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    print(f"converted {n} Labelme files to {args.out}")
    return ExitCode.OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `vision` command group to the `colonypick` parser."""
    vision = subparsers.add_parser("vision", help="synthetic data, training, evaluation, segment")
    sub = vision.add_subparsers(dest="vision_command", metavar="COMMAND")
    vision.set_defaults(func=lambda _a: (vision.print_help(), 2)[1])

    p = sub.add_parser("synth", help="render synthetic plates with exact masks")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--n", type=int, default=100, help="number of images")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=_size, default=RENDER_SIZE,
                   help="WxH (default {}x{})".format(*RENDER_SIZE))
    p.add_argument("--workers", type=int, default=1, help="render processes")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("train", help="train the U-Net (the paper's recipe by default)")
    p.add_argument("--data", action="append", help="folder with images/ and masks/ (repeatable)")
    p.add_argument("--yolo", action="append", help="folder with images/ and labels/ (YOLO boxes, "
                   "drawn as ellipses)")
    p.add_argument("--labelme", action="append", help="folder of Labelme JSON files")
    _label_flags(p)
    p.add_argument("--synth", type=int, default=0, help="also render N synthetic plates")
    p.add_argument("--synth-seed", type=int, default=0)
    p.add_argument("--val-data", action="append", help="validation folders (else a seeded 80/20 "
                   "split of the training data)")
    p.add_argument("--val-yolo", action="append", help="validation YOLO folders")
    p.add_argument("--out", default="runs/vision/unet.pt", help="checkpoint to write")
    p.add_argument("--epochs", type=int, default=80)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--weight-decay", type=float, default=1e-2)
    p.add_argument("--dice-weight", type=float, default=1.0, help="0 = BCE only (the paper)")
    p.add_argument("--dice-per-image", action="store_true",
                   help="Dice of each image averaged over the batch (as eval averages IoU), "
                   "not one Dice of the batch's pixels")
    p.add_argument("--pos-weight", type=float, default=1.0,
                   help="BCE weight of colony pixels (>1 favours recall)")
    p.add_argument("--init", default=None, help="warm start from this checkpoint")
    p.add_argument("--augment", type=int, default=16, help="expansion factor of augmentation")
    p.add_argument("--zoom", type=float, default=0.0,
                   help="fraction of augmented copies that zoom in x1.5-3 (close-up photos)")
    p.add_argument("--ink", type=float, default=0.0,
                   help="fraction of augmented copies with pen writing drawn on the background "
                   "(hard negatives)")
    p.add_argument("--gap", action="store_true",
                   help="cut touching colonies apart in the training masks (2 px separation "
                   "borders; needs instance labels or box labels)")
    p.add_argument("--tile-repeat", type=int, default=1,
                   help="box-labelled tiles (real photos) appear N times in the training split")
    p.add_argument("--hard", type=float, default=0.0,
                   help="with --init: this share of the training renders, those the initial "
                   "model segments worst, appear --hard-repeat times")
    p.add_argument("--hard-repeat", type=int, default=2)
    p.add_argument("--loader-workers", type=int, default=0,
                   help="processes preparing augmented batches (0 = in the training process)")
    p.add_argument("--input-size", type=_size, default=RECIPE_INPUT_SIZE, help="model input WxH")
    p.add_argument("--crop", type=int, default=RECIPE_CROP_PX,
                   help="training crop side [px]; 0 = whole")
    p.add_argument("--base", type=int, default=16, help="U-Net channels at the top level")
    p.add_argument("--depth", type=int, default=4, help="U-Net poolings")
    p.add_argument("--s2d", type=int, default=2, help="space-to-depth factor: the U-Net runs at "
                   "1/S of the input resolution on SxS pixel blocks (2: faster and wider)")
    p.add_argument("--max-channels", type=int, default=64,
                   help="channel cap of the deeper levels (0: base * 2**level)")
    p.add_argument("--focus", type=float, default=0.5,
                   help="share of augmented crops centred on a colony pixel")
    p.add_argument("--val-fraction", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (1 is fastest on a shared CPU)")
    p.add_argument("--workers", type=int, default=1, help="render processes for --synth")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="time budget [min]: the one-cycle LR schedule follows the elapsed "
                   "fraction of it and training stops when it is spent")
    p.add_argument("--json", action="store_true", help="print a JSON summary last")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate on a folder of images")
    p.add_argument("--images", required=True)
    p.add_argument("--masks", default=None, help="PNG masks with the images' stems (255 = colony)")
    p.add_argument("--instances", default=None, help="uint16 instance label PNGs (else the "
                   "masks' connected components)")
    p.add_argument("--counts", nargs="?", const="labels", default=None, metavar="CSV",
                   help="count error: against a CSV of file,count, or without CSV against the "
                   "number of label instances (--masks/--instances) or boxes (--labels)")
    p.add_argument("--ignore", default=None, help="folder of <stem>_ignore.png masks (255 = "
                   "left out of the pixel figures and the strict matching)")
    p.add_argument("--csv", default=None, help="write one row per image here")
    p.add_argument("--labels", default=None, help="YOLO box labels (class cx cy w h) per image")
    p.add_argument("--overlays", default=None, help="write overlay PNGs here")
    p.add_argument("--min-gt-area", type=float, default=12.0,
                   help="ground-truth colonies smaller than this are don't-care [px^2]")
    p.add_argument("--box-tol", type=float, default=1.0, help="box match tolerance [px]")
    p.add_argument("--limit", type=int, default=None, help="first N images only")
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    _post_flags(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("segment", help="segment one image file")
    p.add_argument("image")
    p.add_argument("--json", action="store_true", help="print the SegmentReply JSON")
    p.add_argument("--labelme", default=None, metavar="OUT",
                   help="write the prediction as Labelme polygons (label colony) to OUT.json, "
                   "the image copied beside it; with a folder of images, OUT is a folder")
    p.add_argument("--overlay", default=None, help="write the overlay PNG here")
    p.add_argument("--select", type=selection_arg, default=None, metavar="EXPR",
                   help=SELECT_HELP + "; a colony that fails it is not pickable, its reason "
                   "naming the clause (millimetres: --mm-per-px, else the dish found in the frame "
                   "and --dish-mm)")
    p.add_argument("--mm-per-px", type=float, default=None,
                   help="the frame's scale at the agar [mm/px] for --select (default: from the "
                   "dish found in the frame and --dish-mm)")
    p.add_argument("--dish-mm", type=float, default=DISH_MM,
                   help="inner diameter of the dish (the agar disc vision finds) for --select's "
                   "millimetres [mm]")
    _post_flags(p)
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("count", help="count the colonies of plate photos (clusters by area)")
    p.add_argument("images", nargs="+", help="image files or folders of them")
    p.add_argument("--csv", default=None, help="write one row per image here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--overlay", default=None, metavar="DIR",
                   help="write an overlay PNG per image here (clusters boxed with their count)")
    p.add_argument("--cluster-factor", type=float, default=1.5,
                   help="a non-round colony larger than this multiple of the plate's median "
                   "single-colony area is a cluster, counted as area / median")
    _post_flags(p)
    p.set_defaults(func=cmd_count)

    p = sub.add_parser("quantize", help="write the int8 copy of a checkpoint (fastest on CPU)")
    p.add_argument("--weights", default=None, help="checkpoint .pt (default: shipped weights)")
    p.add_argument("--out", default=None, help="default: <weights stem>.int8.onnx beside it")
    p.add_argument("--n", type=int, default=16, help="synthetic calibration renders")
    p.add_argument("--seed", type=int, default=7, help="seed of the calibration renders")
    p.add_argument("--images", action="append", help="also calibrate on this image folder")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_quantize)

    p = sub.add_parser("average", help="weighted mean of checkpoints (runs from one start)")
    p.add_argument("checkpoints", nargs="+", help="two or more .pt of one architecture")
    p.add_argument("--mix", type=float, nargs="+", default=None,
                   help="fraction of each checkpoint, summing to 1 (default: equal)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_average)

    p = sub.add_parser("labelme", help="convert Labelme JSON to images/ + masks/")
    p.add_argument("src", help="folder of Labelme JSON files")
    p.add_argument("--out", required=True)
    _label_flags(p)
    p.set_defaults(func=cmd_labelme)


def _label_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--colony-label", action="append", default=None, metavar="NAME",
                   help="Labelme label of a colony (repeatable; NAME* matches a prefix; "
                   "default: colony and colony*)")
    p.add_argument("--ignore-label", action="append", default=None, metavar="NAME",
                   help="Labelme label of an ignore region, written to ignore/<stem>_ignore.png "
                   "for vision eval --ignore; vision train does not use them yet (repeatable; "
                   "an exact name wins over the colony* prefix; default: ignore, dontcare, "
                   "dont_care, \"don't care\")")
