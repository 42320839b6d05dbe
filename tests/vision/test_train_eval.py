"""A short training run, the checkpoint it writes, the shipped weights' recipe, inference at any
size, and evaluation."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.evaluate import (
    KEYS,
    evaluate,
    match_boxes,
    match_instances,
    read_counts,
)
from colonypick.services.vision.inference import DEFAULT_WEIGHTS, Segmenter
from colonypick.services.vision.postprocess import PostConfig
from colonypick.services.vision.preprocess import decode_image, fit_size, to_model_input
from colonypick.services.vision.train import mask_scores
from tests.conftest import run_cli


def test_training_writes_best_checkpoint_with_recipe_and_curves(tiny_ckpt: Path) -> None:
    meta = json.loads(tiny_ckpt.with_suffix(".json").read_text())
    assert tiny_ckpt.is_file() and tiny_ckpt.with_name("tiny_curves.png").is_file()
    assert meta["recipe"]["lr"] == 5e-3 and meta["recipe"]["epochs"] == 2
    assert meta["recipe"]["batch_size"] == 4 and meta["recipe"]["augment_factor"] == 2
    assert meta["data"]["train"]["n"] == 8 and meta["data"]["val"]["n"] == 2  # 80/20
    hist = meta["metrics"]["history"]
    assert [h["epoch"] for h in hist] == [1, 2]
    best = meta["metrics"]["best"]
    assert best["val_iou"] == max(h["val_iou"] for h in hist)
    assert all(0 <= h["val_dice"] <= 1 for h in hist)
    assert meta["input_size"] == [160, 120]


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_segmenter_runs_on_any_size_and_both_backends_agree(tiny_ckpt: Path, backend: str
                                                            ) -> None:
    seg = Segmenter(tiny_ckpt, backend=backend, threads=1)
    ref = Segmenter(tiny_ckpt, backend="torch", threads=1)
    rng = np.random.default_rng(0)
    for w, h in [(640, 480), (100, 100), (333, 211)]:
        img = rng.integers(0, 255, (h, w, 3)).astype(np.uint8)
        p = seg.probability(img)
        assert p.shape == (h, w) and p.dtype == np.float32
        assert p.min() >= 0 and p.max() <= 1
        np.testing.assert_allclose(p, ref.probability(img), atol=1e-3)


def test_scaling_rule_fits_inside_the_input_and_pads_to_16() -> None:
    assert fit_size(640, 480, (320, 240)) == (320, 240, 0.5)
    assert fit_size(100, 100, (320, 240))[:2] == (240, 240)
    x, nw, nh = to_model_input(np.zeros((500, 500, 3), np.uint8), (320, 240))
    assert (nw, nh) == (240, 240) and x.shape == (1, 3, 240, 240)
    x, nw, nh = to_model_input(np.zeros((211, 333, 3), np.uint8), (320, 240))
    assert x.shape[2] % 16 == 0 and x.shape[3] % 16 == 0 and nw == 320


def test_headroom_spares_a_frame_shrinking_but_never_enlarges_it() -> None:
    # a 640x480 frame through a 480x360 model: at its own size with 4/3, shrunk with 1
    assert fit_size(640, 480, (480, 360), 4 / 3) == (640, 480, 1.0)
    assert fit_size(640, 480, (480, 360), 1.0) == (480, 360, 0.75)
    # larger frames are shrunk to fit 4/3 of the input, never past their own size
    assert fit_size(1280, 960, (480, 360), 4 / 3) == (640, 480, 0.5)
    assert fit_size(560, 420, (480, 360), 4 / 3) == (560, 420, 1.0)
    # a small image is enlarged to fit the input itself, as the tiles were trained
    assert fit_size(100, 100, (480, 360), 4 / 3) == (360, 360, 3.6)
    x, nw, nh = to_model_input(np.zeros((480, 640, 3), np.uint8), (480, 360), 32, 4 / 3)
    assert (nw, nh) == (640, 480) and x.shape == (1, 3, 480, 640)
    for bad in (0.9, float("nan")):
        with pytest.raises(ValueError, match="headroom"):
            fit_size(640, 480, (480, 360), bad)


def test_the_cli_refuses_a_headroom_below_one_with_a_usage_error(tmp_path: Path) -> None:
    img = tmp_path / "f.png"
    cv2.imwrite(str(img), np.zeros((48, 64, 3), np.uint8))
    for bad in ("0.5", "nan", "x"):
        r = run_cli("vision", "segment", str(img), "--headroom", bad, timeout=120)
        assert r.returncode == 64 and "headroom" in r.stderr and "Traceback" not in r.stderr


def test_segmenter_runs_the_network_at_the_size_its_headroom_gives(tiny_ckpt: Path) -> None:
    img = np.random.default_rng(2).integers(0, 255, (480, 640, 3)).astype(np.uint8)
    shapes = []
    for headroom in (1.0, 2.0):
        seg = Segmenter(tiny_ckpt, backend="onnx", threads=1, headroom=headroom)
        run = seg.runtime.session.run

        def spy(out: object, feeds: dict[str, np.ndarray], run: object = run) -> object:
            shapes.append(feeds["image"].shape[2:])
            return run(out, feeds)  # type: ignore[operator]

        seg.runtime.session.run = spy
        assert seg.probability(img).shape == (480, 640)
    # the tiny model's input is 160x120: 640x480 is shrunk to it, or only to 320x240
    assert shapes == [(120, 160), (240, 320)]
    with pytest.raises(ValueError, match="headroom"):
        Segmenter(tiny_ckpt, backend="onnx", threads=1, headroom=0.5)


@pytest.mark.parametrize(
    ("data", "match"),
    [(b"", "empty"), (b"not an image", "decoded"), (None, "3 channels"), (b"16bit", "8-bit")],
)
def test_decode_should_reject_bad_images_with_a_reason(data: bytes | None, match: str) -> None:
    if data is None:
        data = cv2.imencode(".png", np.zeros((10, 10), np.uint8))[1].tobytes()
    elif data == b"16bit":
        data = cv2.imencode(".png", np.zeros((10, 10, 3), np.uint16))[1].tobytes()
    with pytest.raises(ValueError, match=match):
        decode_image(data)


def test_decode_should_drop_alpha_and_turn_bgr_into_rgb() -> None:
    bgra = np.zeros((4, 4, 4), np.uint8)
    bgra[..., 2] = 255  # red in BGR order
    rgb = decode_image(cv2.imencode(".png", bgra)[1].tobytes())
    assert rgb.shape == (4, 4, 3) and rgb[0, 0, 0] == 255 and rgb[0, 0, 2] == 0


def test_mask_scores() -> None:
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    assert mask_scores(a, b) == (1.0, 1.0, 1.0)
    a[:5] = True
    b[:, :5] = True
    iou, dice, acc = mask_scores(a, b)
    assert iou == pytest.approx(25 / 75) and dice == pytest.approx(0.5) and acc == 0.5


def _col(u: float, v: float, area: float = 50.0) -> ColonyProps:
    return ColonyProps(id=1, centroid=(u, v), pick=(u, v), area_px=area, bbox=(0, 0, 1, 1),
                       circularity=1.0, mean_rgb=(0, 0, 0), score=1.0, inscribed_radius_px=3.0)


def test_instance_matching_counts_hits_misses_splits_and_dont_care() -> None:
    gt = np.zeros((50, 50), np.int32)
    cv2.circle(gt, (10, 10), 5, 1, -1)
    cv2.circle(gt, (30, 10), 5, 2, -1)
    cv2.circle(gt, (10, 40), 5, 3, -1)
    cv2.circle(gt, (40, 40), 1, 4, -1)  # 5 px: don't care
    preds = [_col(10, 10), _col(31, 10), _col(29, 11), _col(25, 30), _col(40, 40, 5.0),
             _col(45, 20, 3.0)]
    tp, fp, fn, err = match_instances(preds, gt, min_gt_area_px=12)
    # 2 hits; a second prediction in colony 2 and one on background are false positives;
    # colony 3 missed; the tiny colony and the tiny background speck do not count
    assert (tp, fp, fn) == (2, 2, 1)
    assert min(err) == pytest.approx(0.0, abs=0.1)


def test_box_matching_is_one_to_one_with_tolerance() -> None:
    boxes = np.array([[10, 10, 6, 6], [30, 30, 6, 6], [60, 60, 4, 4]], np.float64)
    preds = [_col(11, 10), _col(12, 11), _col(33.5, 30), _col(90, 90)]
    assert match_boxes(preds, boxes, tol_px=1.0)[:3] == (2, 2, 1)
    assert match_boxes(preds, boxes, tol_px=0.0)[:3] == (1, 3, 2)
    assert match_boxes([], boxes, 1.0)[:3] == (0, 0, 3)


def test_counts_csv_with_or_without_header(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    p.write_text("file,count\na.png,12\nb.jpg,3\n")
    assert read_counts(p) == {"a": 12, "b": 3}


def test_evaluate_gives_every_key_and_overlays(tiny_ckpt: Path, drawn_set: Path,
                                               tmp_path: Path) -> None:
    seg = Segmenter(tiny_ckpt, threads=1)
    counts = tmp_path / "counts.csv"
    counts.write_text("".join(f"{p.name},5\n" for p in sorted((drawn_set / "images").iterdir())))
    res = evaluate(seg, drawn_set / "images", PostConfig(), masks=drawn_set / "masks",
                   instances=drawn_set / "instances", counts=counts, dish_mode="auto",
                   overlays=tmp_path / "ov")
    assert set(KEYS) <= set(res)
    assert res["n_images"] == 10
    for k in ("iou", "dice", "pixel_accuracy", "latency_ms_median", "latency_ms_p95",
              "count_mape"):
        assert isinstance(res[k], float)
    assert res["latency_ms_p95"] >= res["latency_ms_median"] > 0
    assert res["tp"] + res["fn"] > 0  # the drawn plates have colonies
    assert len(list((tmp_path / "ov").glob("*.png"))) == 10
    # without ground truth the figures that need it are null
    res2 = evaluate(seg, drawn_set / "images", PostConfig(), dish_mode="auto", limit=2)
    assert res2["iou"] is None and res2["f1"] is None and res2["count_mape"] is None
    assert res2["n_images"] == 2


def test_cli_eval_prints_one_json_object_last(tiny_ckpt: Path, drawn_set: Path) -> None:
    r = run_cli("vision", "eval", "--images", str(drawn_set / "images"), "--masks",
                str(drawn_set / "masks"), "--weights", str(tiny_ckpt), "--json", "--limit", "3",
                "--threads", "1", timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(KEYS) <= set(out) and out["n_images"] == 3 and out["count_mape"] is None


def test_cli_segment_json_and_overlay(tiny_ckpt: Path, drawn_set: Path, tmp_path: Path) -> None:
    img = sorted((drawn_set / "images").iterdir())[0]
    ov = tmp_path / "ov.png"
    r = run_cli("vision", "segment", str(img), "--weights", str(tiny_ckpt), "--json",
                "--overlay", str(ov), "--dish", "off", "--threads", "1", timeout=120)
    assert r.returncode == 0, r.stderr
    reply = json.loads(r.stdout.strip().splitlines()[-1])
    assert reply["width"] == 160 and reply["height"] == 120 and "colonies" in reply
    ov_img = cv2.imread(str(ov))
    assert ov_img is not None and ov_img.shape == (120, 160, 3)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"nope")
    r = run_cli("vision", "segment", str(bad), "--weights", str(tiny_ckpt), timeout=120)
    assert r.returncode == 1 and "decoded" in r.stderr


def test_cli_train_short_run(drawn_set: Path, tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    r = run_cli("vision", "train", "--data", str(drawn_set), "--epochs", "1", "--augment", "1",
                "--input-size", "160x120", "--crop", "0", "--base", "4", "--depth", "2",
                "--batch-size", "4", "--out", str(out), "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["epoch"] == 1 and out.is_file()
    assert "--epochs 1" in json.loads(out.with_suffix(".json").read_text())["command"]


def test_cli_synth_writes_images_masks_and_instances(tmp_path: Path) -> None:
    r = run_cli("vision", "synth", "--out", str(tmp_path), "--n", "2", "--seed", "4",
                timeout=120)
    assert r.returncode == 0, r.stderr
    for sub in ("images", "masks", "instances"):
        assert len(list((tmp_path / sub).glob("*.png"))) == 2
    stem = sorted((tmp_path / "images").glob("*.png"))[0].name
    m = cv2.imread(str(tmp_path / "masks" / stem), cv2.IMREAD_GRAYSCALE)
    inst = cv2.imread(str(tmp_path / "instances" / stem), cv2.IMREAD_UNCHANGED)
    assert m is not None and inst is not None and m.shape == (480, 640)
    assert np.array_equal(m > 0, inst > 0)


def test_one_cycle_lr_warms_up_then_anneals() -> None:
    from colonypick.services.vision.train import one_cycle_lr

    assert one_cycle_lr(1.0, 0.0) == pytest.approx(1 / 25)
    assert one_cycle_lr(1.0, 0.1) == pytest.approx(1.0)
    assert one_cycle_lr(1.0, 0.55) == pytest.approx(0.5, abs=0.01)
    assert one_cycle_lr(1.0, 1.0) == pytest.approx(1e-4)
    lrs = [one_cycle_lr(1.0, f / 100) for f in range(10, 101)]
    assert all(a >= b for a, b in itertools.pairwise(lrs))


def test_training_stops_within_its_time_budget(drawn_set: Path, tmp_path: Path) -> None:
    from colonypick.services.vision.data import mask_folder_pairs
    from colonypick.services.vision.train import TrainConfig, train

    pairs = mask_folder_pairs(drawn_set / "images", drawn_set / "masks")
    meta = train(TrainConfig(train_pairs=pairs, out=tmp_path / "m.pt", epochs=1000,
                             batch_size=4, augment_factor=2, input_size=(160, 120), crop=None,
                             base=4, depth=2, max_minutes=0.05))
    hist = meta["metrics"]["history"]
    assert 1 <= len(hist) < 1000
    assert hist[-1]["elapsed_s"] < 0.05 * 60 + 30  # one last validation after the budget


def test_space_to_depth_model_runs_on_any_size_and_both_backends_agree(tmp_path: Path) -> None:
    from colonypick.services.vision.model import create_model, save_checkpoint

    net = create_model("unet", base=8, depth=3, s2d=2, max_channels=16)
    assert net.cfg.pad_multiple == 16 and net.cfg.channels() == [8, 16, 16, 16]
    save_checkpoint(tmp_path / "s2d.pt", net.eval(), {"input_size": [200, 150]})
    onnx = Segmenter(tmp_path / "s2d.pt", backend="onnx", threads=1)
    ref = Segmenter(tmp_path / "s2d.pt", backend="torch", threads=1)
    rng = np.random.default_rng(1)
    for w, h in [(640, 480), (100, 100), (333, 211)]:
        img = rng.integers(0, 255, (h, w, 3)).astype(np.uint8)
        x, _, _ = to_model_input(img, (200, 150), net.cfg.pad_multiple)
        assert x.shape[2] % 16 == 0 and x.shape[3] % 16 == 0
        p = onnx.probability(img)
        assert p.shape == (h, w)
        np.testing.assert_allclose(p, ref.probability(img), atol=1e-3)


def test_tile_repeat_repeats_only_box_tiles() -> None:
    from colonypick.services.vision.data import Pair
    from colonypick.services.vision.train import repeat_tiles

    renders = [Pair(Path(f"r{i}.png"), Path(f"m{i}.png")) for i in range(3)]
    tiles = [Pair(Path(f"t{i}.jpg"), Path(f"t{i}.txt"), "yolo") for i in range(2)]
    out = repeat_tiles(renders + tiles, 4)
    assert sorted(map(str, (p.image for p in out))) == sorted(
        ["r0.png", "r1.png", "r2.png"] + ["t0.jpg", "t1.jpg"] * 4)
    assert repeat_tiles(renders + tiles, 1) == renders + tiles
    assert repeat_tiles(renders, 5) == renders


def test_per_image_dice_weighs_an_empty_crop_as_much_as_a_crowded_one() -> None:
    import torch

    from colonypick.services.vision.train import soft_dice_loss

    crowded = torch.zeros(1, 1, 20, 20)
    crowded[..., :10, :] = 1.0  # 200 colony pixels, predicted right
    empty = torch.zeros(1, 1, 20, 20)  # no colony, 4 pixels of false colony
    logits = torch.full((2, 1, 20, 20), -20.0)
    logits[0, 0, :10, :] = 20.0
    logits[1, 0, :2, :2] = 20.0
    target = torch.cat([crowded, empty])
    pooled = float(soft_dice_loss(logits, target))
    per_image = float(soft_dice_loss(logits, target, per_image=True))
    # pooled: the 4 false pixels hardly count beside the 200 right ones
    assert pooled == pytest.approx(1 - 401 / 405, abs=1e-4)
    # per image: the mean of each image's own loss, the empty one's 1 - 1/5
    singles = [float(soft_dice_loss(logits[i:i + 1], target[i:i + 1])) for i in range(2)]
    assert singles[1] == pytest.approx(0.8, abs=1e-4)
    assert per_image == pytest.approx(sum(singles) / 2, abs=1e-5)


def test_hard_examples_repeat_the_worst_renders_and_never_the_tiles() -> None:
    from colonypick.services.vision.data import Pair
    from colonypick.services.vision.train import repeat_hardest

    renders = [Pair(Path(f"r{i}.png"), Path(f"m{i}.png")) for i in range(4)]
    tile = Pair(Path("t.jpg"), Path("t.txt"), "yolo")
    pairs = [*renders[:2], tile, *renders[2:]]
    out, worst = repeat_hardest(pairs, [0.9, 0.2, 0.0, 0.5, 0.7], 0.5, 3)
    # the tile has the lowest IoU but is not a render; of the 4 renders the worst 2: r1, r2
    assert [pairs[i] for i in worst] == [renders[1], renders[2]]
    assert out[:5] == pairs and sorted(str(p.image) for p in out[5:]) == [
        "r1.png", "r1.png", "r2.png", "r2.png"]
    assert repeat_hardest(pairs, [0.0] * 5, 0.5, 1) == (pairs, [])
    assert repeat_hardest(pairs, [0.0] * 5, 0.1, 3) == (pairs, [])  # rounds to none
    with pytest.raises(ValueError, match="IoUs"):
        repeat_hardest(pairs, [0.0], 0.5, 2)


def test_hard_example_training_needs_an_initial_model_and_records_the_repeats(
        tiny_ckpt: Path, drawn_set: Path, tmp_path: Path) -> None:
    from colonypick.services.vision.data import mask_folder_pairs
    from colonypick.services.vision.train import TrainConfig, train

    pairs = mask_folder_pairs(drawn_set / "images", drawn_set / "masks")
    kw = dict(train_pairs=pairs, out=tmp_path / "h.pt", epochs=1, batch_size=4,
              augment_factor=1, input_size=(160, 120), crop=None, base=4, depth=2,
              hard=0.25, hard_repeat=3)
    with pytest.raises(ValueError, match="init"):
        train(TrainConfig(**kw))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hard_repeat"):
        train(TrainConfig(**{**kw, "hard_repeat": 1}, init=tiny_ckpt))  # type: ignore[arg-type]
    meta = train(TrainConfig(**kw, init=tiny_ckpt))  # type: ignore[arg-type]
    hard = meta["data"]["hard"]
    # 8 training renders (80/20 of 10): the worst 2 appear 3 times
    assert hard["images"] == 2 and hard["repeat"] == 3 and 0 <= hard["iou_at_most"] <= 1
    assert meta["recipe"]["hard"] == 0.25


def test_average_is_the_weighted_mean_and_refuses_other_architectures(
        tiny_ckpt: Path, tmp_path: Path) -> None:
    import torch

    from colonypick.services.vision.model import (
        average_checkpoints,
        create_model,
        load_checkpoint,
        save_checkpoint,
    )

    a, meta = load_checkpoint(tiny_ckpt)
    b = create_model("unet", **{k: v for k, v in a.cfg.__dict__.items()})
    with torch.no_grad():
        for p in b.parameters():
            p.fill_(1.0)
    save_checkpoint(tmp_path / "b.pt", b, {"command": "b"})
    r = run_cli("vision", "average", str(tiny_ckpt), str(tmp_path / "b.pt"), "--mix", "0.25",
                "0.75", "--out", str(tmp_path / "m.pt"), timeout=120)
    assert r.returncode == 0, r.stderr
    m, mmeta = load_checkpoint(tmp_path / "m.pt")
    name, w = next(iter(a.named_parameters()))
    want = (0.25 * w + 0.75).half().float()  # stored in half precision
    assert torch.allclose(dict(m.named_parameters())[name], want, atol=2e-3)
    assert [p["fraction"] for p in mmeta["averaged_from"]] == [0.25, 0.75]
    assert mmeta["input_size"] == meta["input_size"]
    other = create_model("unet", base=a.cfg.base * 2, depth=a.cfg.depth)
    save_checkpoint(tmp_path / "o.pt", other, {})
    with pytest.raises(ValueError, match="architecture"):
        average_checkpoints([tiny_ckpt, tmp_path / "o.pt"])
    with pytest.raises(ValueError, match="summing to 1"):
        average_checkpoints([tiny_ckpt, tmp_path / "b.pt"], [0.5, 0.6])


def test_the_shipped_recipe_parses_and_chains_its_files() -> None:
    # default.json's `reproduce` is what the README sends a user to: every step must be a valid
    # `colonypick` command, and each checkpoint a step reads must be one an earlier step wrote
    import shlex

    from colonypick.cli import build_parser

    meta = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    parser = build_parser()
    written = {"data/synthA", "data/synthB"}
    for line in meta["reproduce"][2:]:
        argv = shlex.split(line.split("  (")[0])
        assert argv[0] == "colonypick", line
        args = parser.parse_args(argv[1:])
        reads = [p for p in [getattr(args, "init", None), getattr(args, "weights", None),
                             *getattr(args, "checkpoints", [])] if p]
        assert all(p in written for p in reads), (line, reads, written)
        assert all(d in written for d in getattr(args, "data", None) or []), line
        out = getattr(args, "out", None)
        if out:
            written.add(out)
    assert "runs/vision/default.pt" in written
    assert meta["reproduce"][0].startswith("colonypick vision synth --out data/synthA")
