"""Vision figures: service latency per 640x480 frame, synthetic accuracy, real tile detection.

1. Latency, end to end inside the service: the `vision/segment` handler (decode of the
   encoded bytes, dish search, network, post-processing, reply model) on held-out 640x480
   synthetic frames encoded as the camera service sends them by default (JPEG, quality 92;
   `--encoding png` for lossless frames), median and p95 over `--n` calls after a warm-up; for
   each backend (int8: ONNX Runtime on the int8 copy of the weights; onnx: float32; torch) and
   thread count asked.
2. Held-out synthetic test set (rendered with a seed the training never used): pixel IoU, Dice,
   colony precision/recall/F1 (pick point inside the ground-truth instance; ground-truth colonies
   under 12 px^2 are don't-care). 2 and 3 run on the backend the service picks (int8 when the
   weights have an int8 copy).
3. Real tiles (colony_v1i_yolov8 valid and test, 100x100, YOLO boxes): detection recall and
   precision (pick point inside the box grown by 1 px, one-to-one), dish search off.
4. Frames larger than the model input: `--n-large` plates of seed 2 drawn at 1280x960 (the
   scenes of the first `--n-large` plates of 2, at twice the resolution): pixel IoU, colony F1
   and latency median (decode, network, post-processing; 1 thread) for each of `--headrooms`.
5. Real plates (shared/data/autocellseg: `benchmark` hand-made masks with the ignore band left
   out, 12 plates; `control_auto` counts only, the authors' automatic pseudo-labels, 6 plates):
   count error (`vision count`'s rule, clusters by area) against the labels, pixel IoU, lenient
   and strict colony figures (see evaluate.FIGURES), time per plate; and side by side on the same
   plates OpenCFU 4.0 (`opencfu -i IMAGE -m auto -d reg|inv|bil`, run from /usr/share/opencfu;
   a row per threshold type): its count (valid objects) error and time per plate. The shipped
   weights were not trained on these plates (none of them was in the project before issue 21);
   a model trained on them must name its held-out split. `--skip-opencfu`, or opencfu not
   installed: that row is skipped with a reason.

    .venv/bin/python bench/vision.py [--weights W] [--synth DIR] [--n 50] [--encoding jpeg|png]
                                     [--n-large 40] [--skip-accuracy] [--json]
                                     [--only-real] [--skip-opencfu] [--opencfu-modes reg inv bil]
                                     [--opencfu-scale 1]
                                     [--real-limit N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = next((d / "shared" / "data" for d in (ROOT, ROOT.parent, ROOT.parent.parent)
             if (d / "shared" / "data").is_dir()), ROOT.parent / "shared" / "data")
TILES = DATA / "colony_v1i_yolov8"  # shared/ in or beside the checkout
REAL = DATA / "autocellseg"
OPENCFU_DIR = Path("/usr/share/opencfu")


def opencfu_count(image: Path, mode: str = "reg", timeout: float = 300) -> tuple[int, float]:
    """OpenCFU 4.0's count of one plate photo (its valid objects) and its wall time [s].

    Runs `opencfu -i IMAGE -m auto -d MODE` from /usr/share/opencfu (where its classifier files
    are); MODE is its threshold type: reg (its default: dark colonies on light), inv (light
    colonies on dark) or bil. Raises RuntimeError when it fails or prints no table.
    """
    import subprocess

    t0 = time.perf_counter()
    r = subprocess.run(["opencfu", "-i", str(image), "-m", "auto", "-d", mode], cwd=OPENCFU_DIR,
                       capture_output=True, text=True, timeout=timeout)
    dt = time.perf_counter() - t0
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    if r.returncode != 0 or not lines or not lines[0].startswith("IsValid"):
        raise RuntimeError(f"opencfu failed on {image} (rc {r.returncode}): {r.stderr[-300:]}")
    return sum(ln.split(",")[0] == "1" for ln in lines[1:]), dt


def opencfu_missing() -> str | None:
    """Why OpenCFU cannot run here, or None when it can."""
    import shutil

    if shutil.which("opencfu") is None:
        return "opencfu not installed (Debian package opencfu; make deps installs it)"
    if not (OPENCFU_DIR / "data").is_dir():
        return f"{OPENCFU_DIR}/data (its classifier files) not found"
    return None


def real_plates(seg: Any, cfg: Any, with_opencfu: bool, limit: int | None,
                modes: tuple[str, ...] = ("reg", "inv", "bil"), scale: float = 1.0
                ) -> dict[str, Any]:
    """Section 5: our figures and OpenCFU's on every real plate set, side by side.

    OpenCFU runs once per threshold type in `modes` (a lab sets it per plate type in its GUI;
    its default `reg` is for dark colonies on a light plate), each its own row; `scale` < 1 runs
    it on shrunk copies of the photos (its time then excludes the shrinking).
    """
    from colonypick.services.vision.data import list_images
    from colonypick.services.vision.evaluate import evaluate, read_counts

    out: dict[str, Any] = {}
    why = None if with_opencfu else "--skip-opencfu"
    why = why or opencfu_missing()
    for name, has_masks in (("benchmark", True), ("control_auto", False)):
        d = REAL / name
        if not (d / "images").is_dir():
            print(f"real plates {name}: skipped ({d} not found)", flush=True)
            continue
        kw: dict[str, Any] = {"counts": d / "counts.csv"}
        if has_masks:
            kw.update(masks=d / "masks", instances=d / "instances", ignore=d / "ignore")
        r = evaluate(seg, d / "images", cfg, dish_mode="auto", limit=limit, **kw)
        row = {k: r[k] for k in ("count_mape", "count_mae", "iou", "precision", "recall",
                                 "strict_precision", "strict_recall", "strict_f1", "recall_all",
                                 "latency_ms_median", "n_images")}
        row["split"] = "all plates (none trained on by the shipped weights)"
        out[f"real_{name}"] = row
        fig = (f"IoU {r['iou']:.4f}, lenient P {r['precision']:.4f} R {r['recall']:.4f}, strict "
               f"P {r['strict_precision']:.4f} R {r['strict_recall']:.4f}, "
               if has_masks else "")
        print(f"real plates {name} ({r['n_images']}, ours {seg.backend}): count error "
              f"{r['count_mape']:.1f} % (mean abs {r['count_mae']:.1f}), {fig}"
              f"{r['latency_ms_median']:.0f} ms/plate median", flush=True)
        if why:
            print(f"real plates {name}, OpenCFU: skipped ({why})", flush=True)
            continue
        want = read_counts(d / "counts.csv")
        files = list_images(d / "images")[:limit] if limit else list_images(d / "images")
        inputs = files
        if scale != 1:  # OpenCFU on a shrunk copy (its default radii suit smaller photos)
            import cv2

            small = Path(tempfile.mkdtemp(prefix="colonypick-opencfu-"))
            inputs = []
            for f in files:
                im = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if im is None:
                    raise RuntimeError(f"cannot read {f}")
                size = (round(im.shape[1] * scale), round(im.shape[0] * scale))
                cv2.imwrite(str(small / f"{f.stem}.png"),
                            cv2.resize(im, size, interpolation=cv2.INTER_AREA))
                inputs.append(small / f"{f.stem}.png")
        for mode in modes:
            apes, aes, secs = [], [], []
            for f in inputs:
                n, dt = opencfu_count(f, mode)
                true = want[f.stem]
                apes.append(abs(n - true) / max(true, 1) * 100)
                aes.append(abs(n - true))
                secs.append(dt)
            key = f"opencfu_{name}_{mode}" + ("" if scale == 1 else f"_x{scale:g}")
            out[key] = {"count_mape": statistics.mean(apes),
                                             "count_mae": statistics.mean(aes),
                                             "s_per_plate_median": statistics.median(secs),
                                             "n_images": len(files), "scale": scale}
            at = "" if scale == 1 else f" on x{scale:g} copies"
            print(f"real plates {name} ({len(files)}), OpenCFU 4.0 -m auto -d {mode}{at}: count "
                  f"error {statistics.mean(apes):.1f} % (mean abs {statistics.mean(aes):.1f}), "
                  f"{1000 * statistics.median(secs):.0f} ms/plate median", flush=True)
        if scale != 1:
            import shutil

            shutil.rmtree(small, ignore_errors=True)
    return out


def latency(weights: Path | None, backend: str, threads: int, frames: list[bytes], n: int
            ) -> dict[str, Any]:
    from colonypick.schemas.vision import SegmentRequest
    from colonypick.services.vision.config import VisionConfig
    from colonypick.services.vision.service import VisionHandlers

    cfg = VisionConfig(weights=str(weights) if weights else None, backend=backend,
                       threads=threads)
    h = VisionHandlers(cfg)
    req = SegmentRequest(dish_mode="auto")
    for f in frames[:3]:
        h.segment(req, f)
    ts, parts = [], []
    for i in range(n):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        rep = h.segment(req, f)
        ts.append(1000 * (time.perf_counter() - t0))
        r = rep[0] if isinstance(rep, tuple) else rep
        parts.append((r.timing.decode_ms, r.timing.model_ms, r.timing.post_ms))
    ts.sort()
    return {
        "backend": h.segmenter.backend,
        "threads": threads,
        "median_ms": statistics.median(ts),
        "p95_ms": ts[int(0.95 * (len(ts) - 1))],
        "decode_ms": statistics.median(p[0] for p in parts),
        "model_ms": statistics.median(p[1] for p in parts),
        "post_ms": statistics.median(p[2] for p in parts),
    }


def encode_frame(path: Path, encoding: str) -> bytes:
    """The bytes of an image file as the camera would send them: PNG as is, or JPEG q92."""
    if encoding == "png":
        return path.read_bytes()
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.imread(str(path)), [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    return bytes(buf)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    ap.add_argument("--synth", default=None, help="held-out synthetic set (default: render "
                    "--n-test plates with seed 2)")
    ap.add_argument("--n-test", type=int, default=100)
    ap.add_argument("--n", type=int, default=50, help="latency calls")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--backends", nargs="+", default=["int8", "onnx", "torch"])
    ap.add_argument("--encoding", choices=["jpeg", "png"], default="jpeg",
                    help="how the latency frames are encoded (the camera's default: jpeg)")
    ap.add_argument("--n-large", type=int, default=40, help="1280x960 plates (0: none)")
    ap.add_argument("--headrooms", type=float, nargs="+", default=[1.0, 4 / 3, 2.0])
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-opencfu", action="store_true", help="no OpenCFU row (slow: ~10 s "
                    "per 12 MP plate)")
    ap.add_argument("--opencfu-modes", nargs="+", default=["reg", "inv", "bil"],
                    choices=["reg", "inv", "bil"], help="OpenCFU threshold types, a row each")
    ap.add_argument("--opencfu-scale", type=float, default=1.0,
                    help="run OpenCFU on copies shrunk by this factor (0.25: 12 MP -> 0.75 MP)")
    ap.add_argument("--real-limit", type=int, default=None, help="first N plates of each real set")
    ap.add_argument("--only-real", action="store_true", help="section 5 only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import torch

    from colonypick.services.vision.evaluate import evaluate
    from colonypick.services.vision.inference import Segmenter
    from colonypick.services.vision.postprocess import PostConfig

    torch.set_num_threads(1)
    weights = Path(args.weights) if args.weights else None
    if args.only_real:
        seg = Segmenter(weights, threads=1)
        res = real_plates(seg, PostConfig(), not args.skip_opencfu, args.real_limit,
                          tuple(args.opencfu_modes), args.opencfu_scale)
        if args.json:
            print(json.dumps(res))
        return 0
    tmp = tempfile.TemporaryDirectory(prefix="colonypick-bench-")
    synth = Path(args.synth) if args.synth else Path(tmp.name) / "synth"
    if not args.synth:
        from colonypick.services.vision.synth import generate

        generate(synth, args.n_test, 2)
    frames = [encode_frame(p, args.encoding) for p in sorted((synth / "images").iterdir())[:20]]
    out: dict[str, Any] = {"latency": [], "encoding": args.encoding}
    lat: list[dict[str, Any]] = out["latency"]
    for backend in args.backends:
        for th in args.threads:
            r = latency(weights, backend, th, frames, args.n)
            lat.append(r)
            print(f"latency {r['backend']:>5} {th} thread(s): median {r['median_ms']:.1f} ms, "
                  f"p95 {r['p95_ms']:.1f} ms (decode {r['decode_ms']:.1f}, model+dish "
                  f"{r['model_ms']:.1f}, post {r['post_ms']:.1f})", flush=True)
    best = min(lat, key=lambda r: r["median_ms"])
    out["latency_ms_median"] = best["median_ms"]
    out["latency_best"] = f"{best['backend']} x{best['threads']}"
    if not args.skip_accuracy:
        seg = Segmenter(weights, threads=1)  # what the service runs: int8 when there is a copy
        out["accuracy_backend"] = seg.backend
        cfg = PostConfig()
        s = evaluate(seg, synth / "images", cfg, masks=synth / "masks",
                     instances=synth / "instances", dish_mode="auto")
        out["synthetic"] = {k: s[k] for k in ("iou", "dice", "pixel_accuracy", "precision",
                                              "recall", "f1", "strict_precision",
                                              "strict_recall", "strict_f1", "recall_all",
                                              "n_empty", "empty_false_colonies", "n_images",
                                              "n_no_dish")}
        print(f"synthetic held-out ({s['n_images']} plates, {seg.backend}; a reported row, not "
              f"a gate): IoU {s['iou']:.4f} Dice {s['dice']:.4f}; lenient P "
              f"{s['precision']:.4f} R {s['recall']:.4f} F1 {s['f1']:.4f}; strict P "
              f"{s['strict_precision']:.4f} R {s['strict_recall']:.4f} F1 "
              f"{s['strict_f1']:.4f}; recall over all colonies {s['recall_all']:.4f}",
              flush=True)
        for split in ("valid", "test"):
            d = TILES / split
            if not d.is_dir():
                continue
            t = evaluate(seg, d / "images", cfg, labels=d / "labels", dish_mode="off")
            out[f"tiles_{split}"] = {k: t[k] for k in ("precision", "recall", "f1", "tp", "fp",
                                                       "fn", "strict_precision",
                                                       "strict_recall", "strict_f1",
                                                       "n_images", "pick_error_px_median")}
            print(f"real tiles {split} ({t['n_images']}): lenient recall {t['recall']:.4f} "
                  f"precision {t['precision']:.4f} F1 {t['f1']:.4f} (tp {t['tp']} fp {t['fp']} "
                  f"fn {t['fn']}); strict (box IoU >= 0.5) P {t['strict_precision']:.4f} R "
                  f"{t['strict_recall']:.4f} F1 {t['strict_f1']:.4f}", flush=True)
        if args.n_large:
            from colonypick.services.vision.synth import generate

            big = Path(tmp.name) / "large"
            generate(big, args.n_large, 2, size=(1280, 960))
            rows: list[dict[str, Any]] = []
            out["large_1280x960"] = rows
            for hr in args.headrooms:
                sh = Segmenter(weights, threads=1, headroom=hr)
                b = evaluate(sh, big / "images", cfg, masks=big / "masks",
                             instances=big / "instances", dish_mode="auto")
                rows.append({"headroom": hr, **{k: b[k] for k in ("iou", "f1", "precision",
                                                                 "recall",
                                                                 "latency_ms_median")}})
                print(f"1280x960 frames ({b['n_images']}), headroom {hr:.2f}: IoU {b['iou']:.4f} "
                      f"F1 {b['f1']:.4f} (P {b['precision']:.4f} R {b['recall']:.4f}), latency "
                      f"median {b['latency_ms_median']:.1f} ms", flush=True)
        out.update(real_plates(seg, cfg, not args.skip_opencfu, args.real_limit,
                               tuple(args.opencfu_modes), args.opencfu_scale))
    tmp.cleanup()
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
