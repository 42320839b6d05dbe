"""The plate renderer: exact labels, camera geometry, determinism, the dataset writer."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from colonypick.services.common.geometry import PinholeCamera, look_at, make_pose
from colonypick.services.vision.synth import generate
from colonypick.sim.plate import (
    AgarSpec,
    ColonySpec,
    Photometric,
    PlateSpec,
    photometric,
    render_texture,
    render_view,
)
from colonypick.sim.synthetic import random_plate, relabel, render_sample


def plate_with(colonies: list[ColonySpec], **kw) -> PlateSpec:
    return PlateSpec(agar=AgarSpec(color=(0.8, 0.75, 0.55), opacity=1.0), colonies=colonies, **kw)


def test_colony_labels_cover_exactly_the_colony_footprint():
    c = ColonySpec(0.01, -0.005, 2e-3, shape="lobed", irregularity=0.25, shape_seed=3)
    tex = render_texture(plate_with([c]), px_per_m=20000)
    ys, xs = np.nonzero(tex.labels == 1)
    px = np.c_[xs / tex.px_per_m + tex.origin_m[0], ys / tex.px_per_m + tex.origin_m[1]]
    assert c.contains(px).all()
    area = len(xs) / tex.px_per_m**2
    poly = c.outline(720)
    true_area = 0.5 * abs(
        np.dot(poly[:, 0], np.roll(poly[:, 1], 1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], 1))
    )
    assert area == pytest.approx(true_area, rel=0.03)


def test_lobed_colonies_are_not_convex_and_distance_is_zero_inside():
    c = ColonySpec(0.0, 0.0, 3e-3, shape="lobed", irregularity=0.3, shape_seed=11)
    poly = c.outline(360).astype(np.float32)
    hull = cv2.convexHull(poly)
    assert cv2.contourArea(hull) > cv2.contourArea(poly) * 1.01
    assert c.distance(np.array([[0.0, 0.0]]))[0] == 0.0
    q = np.array([[0.01, 0.0]])
    far = c.distance(q)[0]
    dense = c.outline(20000)
    assert far == pytest.approx(np.linalg.norm(dense - q, axis=1).min(), abs=1e-6)
    assert 0.0 < far <= 0.01 - c.radius_at(np.array([0.0]))[0] + 1e-9


def test_overlapping_colonies_keep_both_labels_and_touch():
    a = ColonySpec(-1.0e-3, 0.0, 1.5e-3)
    b = ColonySpec(1.0e-3, 0.0, 1.5e-3, color=(0.9, 0.6, 0.2))
    tex = render_texture(plate_with([a, b]), px_per_m=20000)
    assert {1, 2} <= set(np.unique(tex.labels).tolist())
    # merged: the two labels are 4-neighbours somewhere
    lab = tex.labels
    touch = ((lab[:, :-1] == 1) & (lab[:, 1:] == 2)) | ((lab[:, :-1] == 2) & (lab[:, 1:] == 1))
    assert touch.any()


def test_view_puts_each_colony_where_the_camera_model_projects_it():
    cam = PinholeCamera(640, 480, 590.0, 590.0, 319.5, 239.5, (-0.15, 0.03, 0.0, 0.0, 0.0))
    cols = [
        ColonySpec(0.02, 0.01, 1.5e-3, color=(0.1, 0.1, 0.1)),
        ColonySpec(-0.015, -0.02, 1.0e-3, color=(0.1, 0.1, 0.1)),
        ColonySpec(-0.03, 0.02, 2.0e-3, color=(0.1, 0.1, 0.1)),
    ]
    spec = plate_with(cols)
    plate_pose = make_pose(None, (0.18, 0.0, 0.01))
    T = look_at((0.2, 0.02, 0.18), (0.18, 0.0, 0.01), roll_rad=0.3)
    tex = render_texture(spec, 9000)
    img, labels = render_view(tex, cam, T, plate_pose)
    for i, c in enumerate(cols, start=1):
        ys, xs = np.nonzero(labels == i)
        assert len(xs) > 10
        uv = cam.project([[0.18 + c.x_m, c.y_m, 0.01]], T)[0]
        assert math.hypot(xs.mean() - uv[0], ys.mean() - uv[1]) < 1.0
        # and the colony is dark where it is labelled, over light agar
        assert img[labels == i].mean() < 0.3 < img[labels == 0].mean()


def test_a_crop_renders_like_the_same_part_of_the_full_texture():
    spec, _ = random_plate(np.random.default_rng(5))
    full = render_texture(spec, 5000)
    crop = render_texture(spec, 5000, bounds_m=(-0.01, 0.02, -0.015, 0.005))
    i0 = round((crop.origin_m[0] - full.origin_m[0]) * 5000)
    j0 = round((crop.origin_m[1] - full.origin_m[1]) * 5000)
    h, w = crop.alpha.shape
    assert np.array_equal(crop.labels, full.labels[j0 : j0 + h, i0 : i0 + w])
    assert np.abs(crop.rgb - full.rgb[j0 : j0 + h, i0 : i0 + w]).max() < 1e-4


def test_render_sample_is_deterministic_and_masks_match_instances():
    a, ia, ma = render_sample(123)
    b, ib, mb = render_sample(123)
    assert np.array_equal(a, b) and np.array_equal(ia, ib) and ma == mb
    c, _, _ = render_sample(124)
    assert not np.array_equal(a, c)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8 and ia.dtype == np.uint16
    assert ma["colonies"] == len(np.unique(ia)) - 1
    if ma["colonies"]:
        assert set(np.unique(ia).tolist()) == set(range(ma["colonies"] + 1))


def test_relabel_is_consecutive():
    lab = np.array([[0, 7, 7], [3, 0, 9]], dtype=np.uint16)
    out, n = relabel(lab)
    assert n == 3 and out.tolist() == [[0, 2, 2], [1, 0, 3]]


def test_photometric_effects_change_the_image_but_keep_its_size_and_type():
    rng = np.random.default_rng(0)
    img = np.full((120, 160, 3), 0.5, np.float32)
    plain = photometric(img, Photometric(0, 0, 0, 0, blur_sigma_px=0, noise_sigma=0), rng)
    assert plain.dtype == np.uint8 and plain.shape == (120, 160, 3)
    assert np.all(plain == 128)
    busy = photometric(
        img, Photometric(0.3, 0.3, glare=2, noise_sigma=0.05, jpeg_quality=40), rng, (80, 60, 40)
    )
    assert busy.shape == plain.shape and np.abs(busy.astype(int) - 128).mean() > 3
    colour = np.zeros((8, 8, 3), np.float32)
    colour[..., 0] = 0.9
    bw = photometric(
        colour, Photometric(0, 0, 0, blur_sigma_px=0, noise_sigma=0, grayscale=True), rng
    )
    assert np.all(bw[..., 0] == bw[..., 1]) and np.all(bw[..., 1] == bw[..., 2])
    dull = photometric(
        colour, Photometric(0, 0, 0, blur_sigma_px=0, noise_sigma=0, saturation=0.5), rng
    )
    y = 0.299 * 0.9  # luminance of the pure red
    assert dull[0, 0, 0] == int((y + (0.9 - y) * 0.5) * 255 + 0.5)
    assert dull[0, 0, 1] == int((y - y * 0.5) * 255 + 0.5)


def test_generate_writes_images_masks_instances_and_a_manifest(tmp_path):
    generate(tmp_path, 3, seed=7, size=(320, 240))
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["n"] == 3 and len(man["images"]) == 3
    for e in man["images"]:
        img = cv2.imread(str(tmp_path / "images" / f"{e['stem']}.png"))
        mask = cv2.imread(str(tmp_path / "masks" / f"{e['stem']}.png"), cv2.IMREAD_UNCHANGED)
        inst = cv2.imread(str(tmp_path / "instances" / f"{e['stem']}.png"), cv2.IMREAD_UNCHANGED)
        assert img is not None and mask is not None and inst is not None
        assert img.shape == (240, 320, 3)
        assert mask.dtype == np.uint8 and set(np.unique(mask).tolist()) <= {0, 255}
        assert inst.dtype == np.uint16
        assert np.array_equal(mask == 255, inst > 0)
        assert e["colonies"] == len(np.unique(inst)) - 1
    # the same seed gives the same files
    other = tmp_path / "again"
    generate(other, 1, seed=7, size=(320, 240))
    stem = man["images"][0]["stem"]
    a = cv2.imread(str(tmp_path / "images" / f"{stem}.png"))
    b = cv2.imread(str(other / "images" / f"{stem}.png"))
    assert a is not None and b is not None and np.array_equal(a, b)
    with pytest.raises(ValueError):
        generate(tmp_path, -1, seed=0)
