"""Label by correcting: the prediction written as Labelme polygons reads back as the same masks,
and Labelme's label names are honoured on import (colonies, ignore regions, others refused)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from colonypick.services.vision.data import (
    LabelmeError,
    import_labelme,
    labelme_read,
    write_labelme,
)
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[2]
BENCH = next((d / "shared" / "data" / "autocellseg" / "benchmark" for d in
              (ROOT, ROOT.parent, ROOT.parent.parent)
              if (d / "shared" / "data" / "autocellseg").is_dir()),
             ROOT / "shared" / "data" / "autocellseg" / "benchmark")

needs_data = pytest.mark.skipif(not (BENCH / "images").is_dir(),
                                reason="shared/data/autocellseg not beside the checkout")


@pytest.fixture(scope="module")
def plate(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real plate (S. aureus 3) at 1/4 size as a colour PNG, in a folder of its own."""
    d = tmp_path_factory.mktemp("plates")
    img = cv2.imread(str(BENCH / "images" / "saureus_3.jpg"), cv2.IMREAD_COLOR)
    h, w = img.shape[0] // 4, img.shape[1] // 4
    cv2.imwrite(str(d / "plate.png"), cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA))
    return d


def _instances(stem: str, shape: tuple[int, int]) -> np.ndarray:
    """The benchmark's true instances of a plate at `shape` (H, W), each connected piece its own
    label (a colony cut in two by the resize would otherwise be two polygons of one label)."""
    inst = cv2.imread(str(BENCH / "instances" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
    inst = cv2.resize(inst, shape[::-1], interpolation=cv2.INTER_NEAREST).astype(np.int32)
    out = np.zeros(shape, np.int32)
    for i in np.unique(inst[inst > 0]):
        pieces, _ = ndimage.label(inst == i, structure=np.ones((3, 3)))
        out[pieces > 0] = pieces[pieces > 0] + out.max()
    return out


@needs_data
def test_labelme_written_and_imported_gives_back_the_same_masks(plate: Path,
                                                                tmp_path: Path) -> None:
    """write_labelme -> import_labelme on the same labels, in process: exact."""
    png = plate / "plate.png"
    labels = _instances("saureus_3", cv2.imread(str(png)).shape[:2])
    n_inst = len(np.unique(labels[labels > 0]))
    out = tmp_path / "lab" / "plate.json"
    assert write_labelme(labels, png, out) == n_inst > 0
    doc = json.loads(out.read_text())
    assert doc["imagePath"] == "plate.png" and (out.parent / "plate.png").is_file()
    assert len(doc["shapes"]) == n_inst and {s["label"] for s in doc["shapes"]} == {"colony"}
    assert all(s["shape_type"] == "polygon" and len(s["points"]) >= 3 for s in doc["shapes"])
    want = np.zeros(labels.shape, bool)  # each instance with its holes filled (no holes in
    for i in np.unique(labels[labels > 0]):  # a Labelme polygon)
        want |= ndimage.binary_fill_holes(labels == i)
    # import: what `vision train --labelme` reads
    assert import_labelme(out.parent, tmp_path / "imported") == 1
    got = cv2.imread(str(tmp_path / "imported" / "masks" / "plate.png"), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(got > 127, want)
    back = cv2.imread(str(tmp_path / "imported" / "images" / "plate.png"))
    assert np.array_equal(back, cv2.imread(str(png)))
    assert not (tmp_path / "imported" / "ignore").exists()  # no ignore shape, no ignore mask


@needs_data
def test_segment_a_folder_writes_one_labelme_file_per_image(plate: Path, tmp_path: Path) -> None:
    """The CLI smoke check: the prediction as Labelme polygons, one file per image, importable."""
    r = run_cli("vision", "segment", str(plate), "--labelme", str(tmp_path / "out"),
                "--threads", "1", timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["plate.json", "plate.png"]
    doc = json.loads((tmp_path / "out" / "plate.json").read_text())
    assert doc["shapes"] and {s["label"] for s in doc["shapes"]} == {"colony"}
    assert import_labelme(tmp_path / "out", tmp_path / "imported") == 1
    r = run_cli("vision", "segment", str(plate), "--labelme", str(tmp_path / "x.json"),
                timeout=60)
    assert r.returncode == 64 and "OUTDIR" in r.stderr


def _doc(shapes: list[tuple[str, list[list[float]], str]]) -> dict:
    return {"version": "5.4.1", "flags": {}, "imagePath": "p.png", "imageData": None,
            "imageHeight": 40, "imageWidth": 60,
            "shapes": [{"label": lab, "points": pts, "shape_type": kind, "flags": {},
                        "group_id": None} for lab, pts, kind in shapes]}


def test_labelme_label_names_decide_colony_ignore_or_refusal(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "p.png"), np.full((40, 60, 3), 128, np.uint8))
    doc = _doc([("colony", [[2, 2], [10, 2], [10, 10], [2, 10]], "polygon"),
                ("Colony_big", [[20, 20], [30, 30]], "rectangle"),
                ("ignore", [[40, 5], [50, 15]], "rectangle"),
                ("dontcare", [[50, 30], [52, 30]], "circle")])
    (tmp_path / "p.json").write_text(json.dumps(doc))
    _img, mask, ign = labelme_read(tmp_path / "p.json")
    assert mask[5, 5] and mask[25, 25] and not mask[10, 45]
    assert ign[10, 45] and ign[30, 50] and not ign[5, 5]
    out = tmp_path / "out"
    assert import_labelme(tmp_path, out) == 1
    saved = cv2.imread(str(out / "ignore" / "p_ignore.png"), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(saved > 127, ign > 0)
    # a label that is neither: refused, naming the label and the file, nothing written
    doc["shapes"].append({"label": "bubble", "points": [[0, 0], [3, 3]],
                          "shape_type": "rectangle"})
    (tmp_path / "p.json").write_text(json.dumps(doc))
    with pytest.raises(LabelmeError, match=r"'bubble'.*") as exc:
        import_labelme(tmp_path, tmp_path / "out2")
    assert "p.json" in str(exc.value)
    assert not (tmp_path / "out2").exists()
    r = run_cli("vision", "labelme", str(tmp_path), "--out", str(tmp_path / "out3"), timeout=60)
    assert r.returncode == 64 and "bubble" in r.stderr
    # the lab's own names: bubble as an ignore region, cells as colonies
    _img, mask, ign = labelme_read(tmp_path / "p.json", colony_labels=("colony*",),
                                   ignore_labels=("ignore", "dontcare", "bubble"))
    assert ign[1, 1]


def test_an_exact_label_name_wins_over_the_colony_prefix(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "p.png"), np.full((40, 60, 3), 128, np.uint8))
    doc = _doc([("colony", [[2, 2], [10, 10]], "rectangle"),
                ("colony_dust", [[20, 20], [30, 30]], "rectangle")])
    (tmp_path / "p.json").write_text(json.dumps(doc))
    _img, mask, ign = labelme_read(tmp_path / "p.json")  # defaults: colony* takes both
    assert mask[5, 5] and mask[25, 25] and not ign.any()
    _img, mask, ign = labelme_read(tmp_path / "p.json",
                                   ignore_labels=("ignore", "colony_dust"))
    assert mask[5, 5] and not mask[25, 25] and ign[25, 25] and not ign[5, 5]
    r = run_cli("vision", "labelme", str(tmp_path), "--out", str(tmp_path / "o"),
                "--ignore-label", "colony_dust", timeout=60)
    assert r.returncode == 0, r.stderr
    saved = cv2.imread(str(tmp_path / "o" / "ignore" / "p_ignore.png"), cv2.IMREAD_GRAYSCALE)
    assert saved[25, 25] == 255 and saved[5, 5] == 0


@pytest.mark.parametrize(("shape", "why"), [
    (("colony", [[5, 5]], "point"), r"'colony' of type 'point' is not a region"),
    (("colony", [[5, 5], [9, 9]], "line"), r"'colony' of type 'line' is not a region"),
    (("ignore", [[5, 5], [9, 9], [5, 9]], "linestrip"), r"'ignore' of type 'linestrip'"),
    (("colony", [[5, 5], [9, 9]], "mask"), r"'colony' of type 'mask' is not supported"),
    (("colony", [[5, 5], [9, 9]], "polygon"), r"needs at least 3"),
    (("colony", [[5, 5], [9]], "rectangle"), r"points are not a list|needs 2"),
    (("colony", "nonsense", "polygon"), r"points are not a list|needs at least 3"),
    (("colony", [[5, "x"], [9, 9]], "circle"), r"points are not a list"),
])
def test_a_shape_that_is_no_region_or_is_malformed_is_refused(
        tmp_path: Path, shape: tuple[str, object, str], why: str) -> None:
    cv2.imwrite(str(tmp_path / "p.png"), np.full((40, 60, 3), 128, np.uint8))
    (tmp_path / "p.json").write_text(json.dumps(_doc([shape])))  # type: ignore[list-item]
    with pytest.raises(LabelmeError, match=why) as exc:
        labelme_read(tmp_path / "p.json")
    assert "p.json" in str(exc.value)


@pytest.mark.parametrize(("change", "why"), [
    ({"imageData": "not base64 !!"}, "imageData is not valid base64"),
    ({"imageData": "aGVsbG8="}, "imageData is not an image"),  # base64 of "hello"
    ({"shapes": {"label": "colony"}}, "`shapes` is not a list"),
    ({"shapes": ["colony"]}, "`shapes` is not a list"),
])
def test_a_malformed_labelme_file_is_a_labelme_error(tmp_path: Path, change: dict,
                                                     why: str) -> None:
    cv2.imwrite(str(tmp_path / "p.png"), np.full((40, 60, 3), 128, np.uint8))
    (tmp_path / "p.json").write_text(json.dumps({**_doc([]), **change}))
    with pytest.raises(LabelmeError, match=why) as exc:
        labelme_read(tmp_path / "p.json")
    assert "p.json" in str(exc.value)
