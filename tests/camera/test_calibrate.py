"""`colonypick camera calibrate` recovers the intrinsics of rendered checkerboard photos."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from colonypick.services.camera.calibrate import (
    CalibrationError,
    calibrate_images,
    load_intrinsics,
    parse_pattern,
    save_intrinsics,
)
from colonypick.services.common.geometry import PinholeCamera, make_pose, rot_x, rot_y, rot_z
from colonypick.sim.checkerboard import render_checkerboard
from tests.conftest import run_cli

TRUE = PinholeCamera(640, 480, 598.0, 601.0, 324.0, 236.0, (-0.21, 0.07, 0.0012, -0.0015, 0.0))


def boards(n=12, seed=0, pattern=(9, 6), square_m=0.025):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        R = (
            rot_x(rng.uniform(-0.5, 0.5))
            @ rot_y(rng.uniform(-0.5, 0.5))
            @ rot_z(rng.uniform(-0.3, 0.3))
        )
        t = np.array([rng.uniform(-0.15, 0.0), rng.uniform(-0.1, 0.0), rng.uniform(0.35, 0.5)])
        out.append(
            (
                f"view{k:02d}.png",
                render_checkerboard(TRUE, make_pose(R, t), pattern, square_m, 0.01, k),
            )
        )
    return out


def distortion_gap_px(a: PinholeCamera, b: PinholeCamera) -> float:
    """Largest pixel difference between two models' projections of the same rays, over the
    central 80 % of the frame (the boards' corners do not reach the extreme image corners, where
    k3 is extrapolated)."""
    u, v = np.meshgrid(np.linspace(64, 575, 17), np.linspace(48, 431, 13))
    xy = a.undistort_normalized(np.c_[u.ravel(), v.ravel()])
    rays = np.c_[xy, np.ones(len(xy))]
    return float(np.abs(a.project_camera(rays) - b.project_camera(rays)).max())


def test_calibration_recovers_known_intrinsics_and_distortion():
    res = calibrate_images(boards(), (9, 6), 0.025)
    got = PinholeCamera.from_intrinsics(res.intrinsics)
    assert got.fx == pytest.approx(TRUE.fx, rel=5e-3) and got.fy == pytest.approx(TRUE.fy, rel=5e-3)
    assert abs(got.cx - TRUE.cx) < 2 and abs(got.cy - TRUE.cy) < 2
    assert got.dist[0] == pytest.approx(TRUE.dist[0], abs=0.02)
    assert res.rms_px < 0.3
    assert distortion_gap_px(TRUE, got) < 0.5
    # a model without the distortion would be far off at the corners
    plain = PinholeCamera(640, 480, TRUE.fx, TRUE.fy, TRUE.cx, TRUE.cy)
    assert distortion_gap_px(TRUE, plain) > 10


def test_cli_writes_intrinsics_and_prints_json(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for name, g in boards(8, seed=3):
        cv2.imwrite(str(imgs / name), g)
    cv2.imwrite(str(imgs / "blank.png"), np.full((480, 640), 128, np.uint8))
    out = tmp_path / "intr.json"
    r = run_cli(
        "camera",
        "calibrate",
        "--images",
        str(imgs),
        "--pattern",
        "9x6",
        "--square-mm",
        "25",
        "--out",
        str(out),
        "--json",
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout.strip().splitlines()[-1])
    assert fig["views_rejected"] >= 1 and fig["views_used"] >= 6
    intr = load_intrinsics(out)
    assert intr.fx == pytest.approx(TRUE.fx, rel=1e-2) and fig["fx"] == intr.fx
    # bad input: an empty folder is a clear error, exit 1
    empty = tmp_path / "empty"
    empty.mkdir()
    r = run_cli("camera", "calibrate", "--images", str(empty), "--out", str(tmp_path / "x.json"))
    assert r.returncode == 1 and "no images" in r.stderr


def test_too_few_views_and_bad_patterns_are_errors(tmp_path):
    with pytest.raises(CalibrationError):
        calibrate_images(boards(2), (9, 6), 0.025)
    with pytest.raises(CalibrationError):
        parse_pattern("nine by six")
    with pytest.raises(CalibrationError):
        load_intrinsics(tmp_path / "missing.json")
    res = calibrate_images(boards(6, seed=5), (9, 6), 0.025)
    save_intrinsics(res.intrinsics, tmp_path / "i.yaml")
    assert load_intrinsics(tmp_path / "i.yaml") == res.intrinsics


def test_handeye_cli_measures_and_removes_a_camera_pose_error(tmp_path):
    from colonypick.services.camera.calibrate import save_intrinsics
    from colonypick.services.common.geometry import HandEyeCorrection, invert_pose, rotvec_to_matrix

    cam = PinholeCamera(640, 480, 579.0, 579.0, 319.5, 239.5, (-0.08, 0.01, 0.0, 0.0, 0.0))
    R = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    fk_pose = make_pose(R, (0.180, 0.0, 0.170))  # the reference arm's hover pose
    true_pose = fk_pose @ make_pose(rotvec_to_matrix([0.01, -0.012, 0.02]), (0.002, -0.001, 0.0))
    board = make_pose(None, (0.14, -0.025, 0.010))  # 9x6 corners, 10 mm squares, on the agar
    img = render_checkerboard(cam, invert_pose(true_pose) @ board, (9, 6), 0.010, 0.01)
    cv2.imwrite(str(tmp_path / "board.png"), img)
    save_intrinsics(cam.to_intrinsics(), tmp_path / "intr.json")
    (tmp_path / "pose.json").write_text(json.dumps(fk_pose.tolist()))
    out = tmp_path / "handeye.json"
    r = run_cli(
        "camera",
        "handeye",
        "--image",
        str(tmp_path / "board.png"),
        "--intrinsics",
        str(tmp_path / "intr.json"),
        "--camera-pose",
        str(tmp_path / "pose.json"),
        "--board-origin",
        "0.14,-0.025,0.010",
        "--square-mm",
        "10",
        "--out",
        str(out),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout.strip().splitlines()[-1])
    assert fig["corners"] == 54
    assert fig["error_before_mm"] > 2.0 and fig["error_after_mm"] < 0.1
    corr = HandEyeCorrection.from_dict(json.loads(out.read_text()))
    fixed = corr.apply(fk_pose)
    assert np.abs(fixed[:3, 3] - true_pose[:3, 3]).max() < 5e-4
    # no board in the picture: a clear error
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 128, np.uint8))
    r = run_cli(
        "camera",
        "handeye",
        "--image",
        str(tmp_path / "blank.png"),
        "--intrinsics",
        str(tmp_path / "intr.json"),
        "--camera-pose",
        str(tmp_path / "pose.json"),
        "--board-origin",
        "0.14,-0.025,0.010",
        "--out",
        str(tmp_path / "x.json"),
    )
    assert r.returncode == 1 and "no 9x6 board" in r.stderr
