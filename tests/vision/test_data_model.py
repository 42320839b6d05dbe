"""Datasets (Labelme, PNG masks, YOLO boxes), augmentation, split, and the U-Net itself."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from colonypick.services.vision.data import (
    Pair,
    SegDataset,
    augment,
    boxes_to_mask,
    import_labelme,
    ink,
    labelme_to_mask,
    load_pair,
    mask_folder_pairs,
    read_yolo_boxes,
    separate,
    split,
    yolo_pairs,
)
from colonypick.services.vision.model import (
    count_parameters,
    create_model,
    load_checkpoint,
    save_checkpoint,
)
from tests.conftest import ROOT

# the shared data folder sits beside the checkout
TILES = ROOT.parent / "shared" / "data" / "colony_v1i_yolov8"
needs_tiles = pytest.mark.skipif(not TILES.exists(), reason=f"the shared tiles {TILES} are absent")


def _labelme(tmp: Path, embed: bool) -> Path:
    img = np.full((60, 80, 3), 90, np.uint8)
    cv2.imwrite(str(tmp / "plate.png"), img)
    doc = {
        "version": "5.4.1",
        "shapes": [
            {"label": "colony", "points": [[10, 10], [30, 10], [30, 30], [10, 30]],
             "shape_type": "polygon"},
            {"label": "colony", "points": [[60, 40], [65, 40]], "shape_type": "circle"},
            {"label": "colony", "points": [[40, 50], [45, 55]], "shape_type": "rectangle"},
        ],
        "imagePath": "plate.png",
        "imageData": base64.b64encode((tmp / "plate.png").read_bytes()).decode() if embed
        else None,
        "imageHeight": 60,
        "imageWidth": 80,
    }
    p = tmp / "plate.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("embed", [True, False])
def test_labelme_polygons_should_become_masks(tmp_path: Path, embed: bool) -> None:
    p = _labelme(tmp_path, embed)
    img, mask = labelme_to_mask(p)
    assert img.shape == (60, 80, 3) and mask.shape == (60, 80)
    assert mask[20, 20] == 1 and mask[5, 5] == 0
    assert mask[40, 60] == 1 and mask[40, 66] == 0  # circle of radius 5
    assert mask[52, 42] == 1
    assert 21 * 21 <= (mask[:35, :35]).sum() <= 22 * 22
    n = import_labelme(tmp_path, tmp_path / "out")
    assert n == 1
    pairs = mask_folder_pairs(tmp_path / "out" / "images", tmp_path / "out" / "masks")
    _, mask2 = load_pair(pairs[0])
    assert np.array_equal(mask2, mask)


def test_mask_folder_needs_a_mask_per_image(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(FileNotFoundError, match=r"a\.png"):
        mask_folder_pairs(tmp_path / "images", tmp_path / "masks")


@needs_tiles
def test_yolo_boxes_should_become_ellipses() -> None:
    pairs = yolo_pairs(TILES / "test" / "images", TILES / "test" / "labels")
    assert len(pairs) == 138
    img, mask = load_pair(pairs[0])
    boxes = read_yolo_boxes(pairs[0].mask, 100, 100)
    assert img.shape == (100, 100, 3) and len(boxes) > 0
    for cx, cy, _, _ in boxes:
        assert mask[int(cy), int(cx)] == 1
    m = boxes_to_mask(np.array([[50, 50, 20, 10]]), (100, 100), shrink=1.0)
    assert m[50, 59] == 1 and m[50, 61] == 0 and m[54, 50] == 1 and m[56, 50] == 0


def test_gap_should_cut_touching_colonies_apart(tmp_path: Path) -> None:
    inst = np.zeros((60, 90), np.int32)
    cv2.circle(inst, (25, 30), 12, 1, -1)
    cv2.circle(inst, (46, 30), 10, 2, -1)  # drawn over the first: they touch
    cv2.circle(inst, (78, 30), 6, 3, -1)  # alone
    m = separate(inst)
    assert cv2.connectedComponents((inst > 0).astype(np.uint8))[0] == 3
    assert cv2.connectedComponents(m, connectivity=8)[0] == 4  # background + 3
    alone = np.zeros_like(m)
    cv2.circle(alone, (78, 30), 6, 1, -1)
    assert np.array_equal(m[:, 70:], alone[:, 70:])  # a lone colony keeps its whole mask
    # a synthetic set's instances are used when asked; box ellipses are cut too
    for sub in ("images", "masks", "instances"):
        (tmp_path / sub).mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((60, 90, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "masks" / "a.png"), ((inst > 0) * 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "instances" / "a.png"), inst.astype(np.uint16))
    pair = mask_folder_pairs(tmp_path / "images", tmp_path / "masks")[0]
    assert np.array_equal(load_pair(pair)[1], (inst > 0).astype(np.uint8))
    assert np.array_equal(load_pair(pair, gap=True)[1], m)
    boxes = np.array([[25, 30, 28, 28], [46, 30, 24, 24]], np.float64)
    assert cv2.connectedComponents(boxes_to_mask(boxes, (60, 90)))[0] == 2
    assert cv2.connectedComponents(boxes_to_mask(boxes, (60, 90), gap=True))[0] == 3


def test_split_should_be_seeded_disjoint_and_80_20() -> None:
    tr, va = split(50, 0.2, seed=7)
    assert len(va) == 10 and len(tr) == 40 and not set(tr) & set(va)
    assert sorted(tr + va) == list(range(50))
    assert split(50, 0.2, seed=7) == (tr, va)
    assert split(50, 0.2, seed=8) != (tr, va)
    with pytest.raises(ValueError):
        split(1)


def test_augment_should_keep_mask_aligned_with_image() -> None:
    rng = np.random.default_rng(0)
    img = np.full((120, 160, 3), (40, 90, 40), np.uint8)
    mask = np.zeros((120, 160), np.uint8)
    cv2.circle(mask, (80, 60), 12, 1, -1)
    img[mask > 0] = (250, 250, 250)
    for _ in range(10):
        a, m = augment(img, mask, rng)
        assert a.shape == img.shape and a.dtype == np.uint8 and m.shape == mask.shape
        assert set(np.unique(m)) <= {0, 1}
        if m.sum() > 50:
            # the disc stays brighter than its surroundings where the mask says so
            inner = cv2.erode(m, np.ones((5, 5), np.uint8)) > 0
            outer = cv2.dilate(m, np.ones((9, 9), np.uint8)) == 0
            if inner.any() and outer.any():
                assert a[inner].mean() > a[outer].mean() + 40


def test_ink_should_write_on_the_background_only_and_keep_the_mask() -> None:
    img = np.full((240, 320, 3), (200, 170, 110), np.uint8)
    mask = np.zeros((240, 320), np.uint8)
    cv2.circle(mask, (160, 120), 30, 1, -1)
    img[mask > 0] = (250, 250, 240)
    changed_any = False
    for seed in range(6):
        a, m = ink(img, mask, np.random.default_rng(seed), words=3)
        assert a.shape == img.shape and a.dtype == np.uint8
        assert np.array_equal(m, mask)
        assert np.array_equal(a[mask > 0], img[mask > 0])  # colony pixels untouched
        changed = np.abs(a.astype(int) - img.astype(int)).sum(axis=2) > 30
        assert not changed[mask > 0].any()
        # ink is darker than the agar it covers
        if changed.any():
            changed_any = True
            assert a[changed].mean() < img[changed].mean() - 30
    assert changed_any


def test_dataset_expands_x16_with_the_original_first(tmp_path: Path) -> None:
    from tests.vision.drawn import write_set

    d = write_set(tmp_path, 3, seed=1, size=(160, 120))
    pairs = mask_folder_pairs(d / "images", d / "masks")
    ds = SegDataset(pairs, (160, 120), factor=16)
    assert len(ds) == 48
    x0, y0 = ds[0]
    img, mask = load_pair(pairs[0])
    assert x0.shape == (3, 128, 160) and y0.shape == (1, 128, 160)  # padded to x16
    assert torch.allclose(x0[:, :120], torch.from_numpy(img.transpose(2, 0, 1)).float() / 255)
    assert torch.equal(y0[0, :120], torch.from_numpy(mask).float())
    x1, _ = ds[1]
    assert not torch.equal(x1, x0)
    assert torch.equal(ds[1][0], x1)  # deterministic per copy
    crop = SegDataset(pairs, (160, 120), factor=2, crop=(64, 64))
    assert crop[3][0].shape == (3, 64, 64)
    # a 100x100 image scaled to fit 160x120 becomes 120x120 (aspect kept)
    if not TILES.exists():
        pytest.skip(f"the shared tiles {TILES} are absent (the rest of the test passed)")
    p = Pair(TILES / "test" / "images" / sorted((TILES / "test" / "images").iterdir())[0].name,
             TILES / "test" / "labels" / (sorted((TILES / "test" / "images").iterdir())[0].stem
                                          + ".txt"), "yolo")
    tx, ty = SegDataset([p], (160, 120), factor=1)[0]
    assert tx.shape == (3, 128, 128) and ty.shape == (1, 128, 128)


@pytest.mark.parametrize(("h", "w"), [(240, 320), (128, 128), (48, 64)])
def test_unet_should_map_images_to_logits_of_the_same_size(h: int, w: int) -> None:
    net = create_model("unet", base=4, depth=3).eval()
    with torch.no_grad():
        y = net(torch.rand(2, 3, h, w))
    assert y.shape == (2, 1, h, w)


def test_checkpoint_roundtrip_keeps_outputs(tmp_path: Path) -> None:
    net = create_model("unet", base=4, depth=2).eval()
    save_checkpoint(tmp_path / "m.pt", net, {"input_size": [64, 48], "note": Path("x")})
    back, meta = load_checkpoint(tmp_path / "m.pt")
    x = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        assert torch.allclose(net(x), back(x), atol=2e-2)  # fp16 storage
    assert meta["input_size"] == [64, 48] and meta["note"] == "x"
    assert count_parameters(back) == count_parameters(net)
    with pytest.raises(ValueError, match="unknown model"):
        create_model("resnet")


@pytest.mark.parametrize("s2d", [1, 2])
def test_unet_variants_should_keep_the_size_and_refuse_a_bad_one(s2d: int) -> None:
    net = create_model("unet", base=4, depth=2, s2d=s2d, max_channels=8).eval()
    m = net.cfg.pad_multiple
    assert m == 4 * s2d
    with torch.no_grad():
        assert net(torch.rand(1, 3, 3 * m, 5 * m)).shape == (1, 1, 3 * m, 5 * m)
        if s2d == 2:
            with pytest.raises(RuntimeError):
                net(torch.rand(1, 3, 3 * m + 2, 5 * m))  # not a multiple: no silent misalignment


def test_augmented_crops_should_keep_the_mask_aligned_and_find_the_colonies(tmp_path: Path
                                                                            ) -> None:
    from tests.vision.drawn import write_set

    d = write_set(tmp_path, 2, seed=3, size=(320, 240))
    pairs = mask_folder_pairs(d / "images", d / "masks")
    ds = SegDataset(pairs, (320, 240), factor=16, crop=(64, 64), focus=1.0, zoom_fraction=0.5)
    frac = []
    for i in range(len(ds)):
        x, y = ds[i]
        assert x.shape == (3, 64, 64) and y.shape == (1, 64, 64)
        assert set(torch.unique(y).tolist()) <= {0.0, 1.0}
        frac.append(float(y.mean()))
    _, mask = load_pair(pairs[0])
    # centred on colonies, augmented crops hold far more colony than the plate does on average
    assert np.mean(frac[1:16]) > 2 * mask.mean()
    assert torch.equal(ds[5][0], ds[5][0])  # deterministic per (pair, copy, epoch)
    ds.epoch = 1
    assert not torch.equal(ds[5][0], SegDataset(pairs, (320, 240), 16, (64, 64), focus=1.0)[5][0])
    # the drawn colonies are bright discs: where the crop's mask says colony, it is brighter
    bright = [float(x[:, y[0] > 0].mean() - x[:, y[0] == 0].mean())
              for x, y in (ds[i] for i in range(1, 16)) if 0 < float(y.mean()) < 1]
    assert np.median(bright) > 0.1
