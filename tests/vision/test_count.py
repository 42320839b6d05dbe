"""Counting (`vision count`, clusters by area) and the eval figures that hide nothing (strict
matching, all-colony recall, empty plates apart, per-image CSV), on real plates through the
shipped model."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.count import count_colonies, read_plate
from colonypick.services.vision.evaluate import FIGURES, KEYS, evaluate, match_strict
from colonypick.services.vision.inference import Segmenter
from colonypick.services.vision.postprocess import PostConfig
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]
# shared/data in the checkout, beside it (/work/main -> /work/shared) or beside a worktree's parent
BENCH = next((d / "shared" / "data" / "autocellseg" / "benchmark" for d in
              (ROOT, ROOT.parent, ROOT.parent.parent)
              if (d / "shared" / "data" / "autocellseg").is_dir()),
             ROOT / "shared" / "data" / "autocellseg" / "benchmark")
PLATES = ("ecoli_3", "saureus_3")  # 32 and 13 colonies: the smallest counts, quick to check
DOWN = 4  # 4032x3024 -> 1008x756: runs whole through the model (headroom 2)

needs_data = pytest.mark.skipif(not (BENCH / "images").is_dir(),
                                reason="shared/data/autocellseg not beside the checkout")


def _colony(i: int, area: float, circ: float) -> ColonyProps:
    return ColonyProps(id=i, centroid=(0.0, 0.0), pick=(0.0, 0.0), area_px=area,
                       bbox=(0, 0, 1, 1), circularity=circ, mean_rgb=(0.0, 0.0, 0.0), score=1.0,
                       inscribed_radius_px=1.0)


def test_an_unsplit_cluster_counts_its_area_over_the_median_single_colony() -> None:
    cols = [_colony(i, a, 0.9) for i, a in enumerate([90, 100, 110, 100, 300])]  # 300: round
    cols += [_colony(5, 320, 0.3), _colony(6, 120, 0.3)]  # a clump of ~3; a ragged single
    c = count_colonies(cols)
    assert c.median_area_px == 100
    assert c.per_colony == [1, 1, 1, 1, 1, 3, 1]  # a big round one is one colony; 120 < 1.5x
    assert (c.total, c.n_found, c.n_clusters) == (9, 7, 1)
    # a plate of clumps only: the median clump is the reference, each counts at least 1
    only = count_colonies([_colony(0, 50, 0.2), _colony(1, 60, 0.2), _colony(2, 400, 0.2)])
    assert only.per_colony == [1, 1, 7]
    assert count_colonies([]).total == 0
    with pytest.raises(ValueError, match="cluster_factor"):
        count_colonies(cols, cluster_factor=0.5)


def test_a_cluster_count_rounds_half_up_and_needs_enough_round_colonies_as_reference() -> None:
    # median 100: a clump of 250 is 2.5 colonies -> 3 (Python's round would give 2, to even)
    cols = [_colony(i, 100, 0.9) for i in range(3)] + [_colony(3, 250, 0.3)]
    assert count_colonies(cols).per_colony == [1, 1, 1, 3]
    # one round speck is no reference: the median of all instances (100) is, not the speck's 10
    few = [_colony(0, 10, 0.9), _colony(1, 100, 0.3), _colony(2, 100, 0.3),
           _colony(3, 300, 0.3)]
    c = count_colonies(few)
    assert c.median_area_px == 100 and c.per_colony == [1, 1, 1, 3]
    # three round colonies among twenty clumps are too small a share to be the reference
    crowd = [_colony(i, 10, 0.9) for i in range(3)]
    crowd += [_colony(3 + i, 100, 0.3) for i in range(19)] + [_colony(22, 400, 0.3)]
    c = count_colonies(crowd)
    assert c.median_area_px == 100 and c.per_colony[-1] == 4 and c.total == 26
    # with enough round colonies (3 of 5) their median is the reference
    ok = [_colony(i, 50, 0.9) for i in range(3)] + [_colony(3, 100, 0.3), _colony(4, 160, 0.3)]
    c = count_colonies(ok)
    assert c.median_area_px == 50 and c.per_colony == [1, 1, 1, 2, 3]


def test_strict_matching_needs_half_the_mask_and_counts_small_colonies() -> None:
    gt = np.zeros((40, 60), np.int32)
    gt[5:15, 5:15] = 1  # 100 px
    gt[5:15, 30:40] = 2  # 100 px
    gt[30:32, 50:52] = 3  # a 4 px colony: don't-care for the lenient figures, counted here
    pred = np.zeros_like(gt)
    pred[5:15, 6:15] = 7  # IoU 0.9 with 1
    pred[5:15, 36:46] = 9  # IoU 4/16 with 2: not a match
    assert match_strict(pred, gt) == (1, 1, 2)
    # one prediction covering two colonies matches at most one of them
    merged = np.zeros_like(gt)
    merged[5:15, 5:40] = 1
    assert match_strict(merged, gt) == (0, 1, 3)
    # the ignore band leaves pixels out: prediction 9 restricted to the valid part matches 2
    valid = np.ones(gt.shape, bool)
    valid[:, 40:] = False
    valid[:, 30:36] = False
    assert match_strict(pred, gt, valid=valid)[0] == 2


@pytest.fixture(scope="module")
def real_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two real benchmark plates at 1/4 size (images, masks, instances, ignore) + one empty.

    The empty plate is a real plate whose mask is cleared: whatever the model finds there is a
    false colony, reported apart.
    """
    root = tmp_path_factory.mktemp("real")
    for sub in ("images", "masks", "instances", "ignore"):
        (root / sub).mkdir()
    rows = []
    for stem in (*PLATES, "empty"):
        src = "paeruginosa_3" if stem == "empty" else stem
        img = cv2.imread(str(BENCH / "images" / f"{src}.jpg"), cv2.IMREAD_GRAYSCALE)
        h, w = img.shape[0] // DOWN, img.shape[1] // DOWN
        cv2.imwrite(str(root / "images" / f"{stem}.png"),
                    cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA))
        inst = cv2.imread(str(BENCH / "instances" / f"{src}.png"), cv2.IMREAD_UNCHANGED)
        inst = cv2.resize(inst, (w, h), interpolation=cv2.INTER_NEAREST)
        ign = cv2.imread(str(BENCH / "ignore" / f"{src}_ignore.png"), cv2.IMREAD_GRAYSCALE)
        ign = cv2.resize(ign, (w, h), interpolation=cv2.INTER_NEAREST)
        if stem == "empty":
            inst[:] = 0
            ign[:] = 0
        cv2.imwrite(str(root / "instances" / f"{stem}.png"), inst)
        cv2.imwrite(str(root / "masks" / f"{stem}.png"), ((inst > 0) * 255).astype(np.uint8))
        cv2.imwrite(str(root / "ignore" / f"{stem}_ignore.png"), ign)
        rows.append(len(np.unique(inst[inst > 0])))
    return root


@needs_data
def test_vision_count_counts_real_plates_with_csv_json_and_overlays(real_set: Path,
                                                                    tmp_path: Path) -> None:
    imgs = [str(real_set / "images" / f"{s}.png") for s in PLATES]
    r = run_cli("vision", "count", *imgs, "--json", "--csv", str(tmp_path / "c.csv"),
                "--overlay", str(tmp_path / "ov"), "--threads", "1", timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    counts = [row["count"] for row in out["images"]]
    assert out["total"] == sum(counts) and out["n_images"] == 2
    true = [len(np.unique(i[i > 0])) for i in
            (cv2.imread(str(real_set / "instances" / f"{s}.png"), cv2.IMREAD_UNCHANGED)
             for s in PLATES)]
    # the shipped model counts these plates roughly right
    for got, want in zip(counts, true, strict=True):
        assert abs(got - want) <= max(3, 0.5 * want), (counts, true)
    with open(tmp_path / "c.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(row["count"]) for row in rows] == counts
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == [f"{s}.png" for s in PLATES]
    # a folder counts every image in it (the two plates copied into one, in name order)
    folder = tmp_path / "folder"
    folder.mkdir()
    for s in PLATES:
        (folder / f"{s}.png").write_bytes((real_set / "images" / f"{s}.png").read_bytes())
    (folder / "notes.txt").write_text("not an image")
    r = run_cli("vision", "count", str(folder), "--json", "--threads", "1", timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert [Path(row["file"]).name for row in got["images"]] == [f"{s}.png" for s in PLATES]
    assert [row["count"] for row in got["images"]] == counts and got["n_images"] == 2


def test_vision_count_refuses_bad_input_before_the_model_loads(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Usage errors (exit 64) naming the flag or path, in process (fast). The `--weights` given
    does not exist: had the model been loaded first, that would have failed differently."""
    from colonypick.cli import main

    img = tmp_path / "p.png"
    cv2.imwrite(str(img), np.full((20, 20, 3), 128, np.uint8))
    w = ["--weights", str(tmp_path / "no_weights.pt")]
    cases = [
        (["count", str(img), str(tmp_path / "nope.png")], "nope.png"),
        (["count", str(img), "--cluster-factor", "0.5"], "--cluster-factor"),
        (["count", str(img), "--min-circularity", "2"], "--min-circularity"),
        (["eval", "--images", str(tmp_path), "--masks", str(tmp_path), "--min-circularity",
          "-0.1"], "--min-circularity"),
        (["eval", "--images", str(tmp_path), "--counts", str(tmp_path / "missing.csv")],
         "missing.csv"),
        (["eval", "--images", str(tmp_path), "--masks", str(tmp_path), "--ignore",
          str(tmp_path / "no_such_dir")], "no_such_dir"),
        (["eval", "--images", str(tmp_path / "no_images")], "no_images"),
        (["eval", "--images", str(tmp_path), "--counts"], "--masks"),  # count what? no labels
    ]
    for argv, named in cases:
        assert main(["vision", *argv, *w]) == 64, argv
        err = capsys.readouterr().err
        assert named in err and err.startswith("error:"), (argv, err)


@needs_data
def test_eval_reports_strict_lenient_counts_and_empty_plates_apart(real_set: Path,
                                                                   tmp_path: Path) -> None:
    seg = Segmenter(None, threads=1)
    res = evaluate(seg, real_set / "images", PostConfig(), masks=real_set / "masks",
                   instances=real_set / "instances", ignore=real_set / "ignore",
                   counts="labels", dish_mode="auto", csv_out=tmp_path / "rows.csv")
    assert set(KEYS) <= set(res)
    # the empty plate has no count percentage: left out of the count error, its count apart
    assert res["n_empty"] == 1 and res["n_counted"] == 2 and res["n_empty_counted"] == 1
    with open(tmp_path / "rows.csv") as fh:
        rows = {row["file"]: row for row in csv.DictReader(fh)}
    assert set(rows) == {"ecoli_3.png", "saureus_3.png", "empty.png"}
    empty = rows["empty.png"]
    assert empty["empty"] == "1" and empty["iou"] == ""  # not an IoU of 0 in the mean
    assert res["empty_false_colonies"] == int(empty["found"]) > 0  # the plate's real colonies
    ious = [float(rows[f"{s}.png"]["iou"]) for s in PLATES]
    assert res["iou"] == pytest.approx(np.mean(ious), abs=1e-4)
    # strict can only be harder than lenient; all-colony recall at most the lenient one
    assert res["strict_recall"] <= res["recall"] + 1e-9
    assert res["recall_all"] <= res["recall"] + 1e-9
    assert res["empty_count_false"] == int(empty["count"]) > 0
    assert empty["count_error"] == empty["count"] and empty["n_true"] == "0"
    errs = [abs(int(rows[f"{s}.png"]["count_error"])) for s in PLATES]
    true = [int(rows[f"{s}.png"]["n_true"]) for s in PLATES]
    assert res["count_mae"] == pytest.approx(np.mean(errs))
    assert res["count_mape"] == pytest.approx(
        np.mean([100 * e / t for e, t in zip(errs, true, strict=True)]), abs=1e-6)
    assert set(FIGURES) >= {"strict_precision/strict_recall/strict_f1", "recall_all"}


@needs_data
def test_a_grayscale_photo_reads_as_gray_rgb() -> None:
    img = read_plate(BENCH / "images" / "saureus_3.jpg")
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert np.array_equal(img[..., 0], img[..., 2])
