"""Pinhole geometry: projection, back-projection, distortion, homography, hand-eye."""

from __future__ import annotations

import math

import numpy as np
import pytest

from colonypick.services.common.geometry import (
    GeometryError,
    HandEyeCorrection,
    PinholeCamera,
    intersect_plane,
    invert_pose,
    look_at,
    make_pose,
    matrix_to_rotvec,
    rot_x,
    rot_z,
    rotvec_to_matrix,
)

DIST = (-0.21, 0.06, 0.0012, -0.0008, -0.01)


def camera(dist=DIST) -> PinholeCamera:
    return PinholeCamera(640, 480, 585.0, 590.0, 322.0, 236.5, dist)


def hover_pose() -> np.ndarray:
    """The reference arm's hover pose (robots/README.md): 0.16 m above the agar, looking down."""
    R = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return make_pose(R, (0.180, 0.0, 0.170))


def test_known_pose_projects_plate_centre_to_principal_point_and_axes_as_documented():
    cam = camera(dist=(0, 0, 0, 0, 0))
    T = hover_pose()
    uv = cam.project([[0.180, 0.0, 0.010], [0.180, -0.010, 0.010], [0.170, 0.0, 0.010]], T)
    assert uv[0] == pytest.approx([cam.cx, cam.cy])
    # image x (right) is -y of base, image y (down) is -x of base; 10 mm at 160 mm -> f/16 px
    assert uv[1] == pytest.approx([cam.cx + cam.fx * 0.010 / 0.160, cam.cy])
    assert uv[2] == pytest.approx([cam.cx, cam.cy + cam.fy * 0.010 / 0.160])


def test_project_then_backproject_round_trips_within_a_micrometre():
    cam = camera()
    T = look_at((0.15, 0.03, 0.22), (0.18, 0.0, 0.01), roll_rad=0.4)
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(0.14, 0.22, 200), rng.uniform(-0.04, 0.04, 200), np.full(200, 0.01)]
    uv = cam.project(P, T)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
    assert inside.sum() > 150
    back = cam.backproject_to_height(uv[inside], T, 0.01)
    assert np.abs(back - P[inside]).max() < 1e-6


def test_backproject_onto_a_tilted_plane():
    cam = camera()
    T = look_at((0.0, 0.0, 0.3), (0.01, 0.0, 0.0))
    n = rot_x(0.3) @ np.array([0.0, 0.0, 1.0])
    p0 = np.array([0.0, 0.0, 0.02])
    rng = np.random.default_rng(1)
    # points on that plane
    u = np.cross(n, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    P = p0 + rng.uniform(-0.03, 0.03, (50, 1)) * u + rng.uniform(-0.03, 0.03, (50, 1)) * v
    back = cam.backproject_to_plane(cam.project(P, T), T, p0, n)
    assert np.abs(back - P).max() < 1e-6


def test_distortion_round_trip_and_it_really_distorts():
    cam = camera()
    rng = np.random.default_rng(2)
    uv = np.c_[rng.uniform(0, 640, 500), rng.uniform(0, 480, 500)]
    xy = cam.undistort_normalized(uv)
    xyd = cam.distort_normalized(xy)
    again = np.c_[xyd[:, 0] * cam.fx + cam.cx, xyd[:, 1] * cam.fy + cam.cy]
    assert np.abs(again - uv).max() < 1e-6
    # a corner moves by several pixels with this lens
    plain = np.c_[(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy]
    assert np.abs(plain - xy).max() * cam.fx > 5


def test_distortion_matches_opencv_projectpoints():
    import cv2

    cam = camera()
    T = look_at((0.1, 0.0, 0.25), (0.12, 0.01, 0.0))
    P = np.random.default_rng(3).uniform([0.07, -0.05, 0.0], [0.17, 0.06, 0.0], (40, 3))
    cTb = invert_pose(T)
    rvec, _ = cv2.Rodrigues(cTb[:3, :3])
    ref, _ = cv2.projectPoints(P, rvec, cTb[:3, 3], cam.K, cam.D)
    assert np.abs(ref.reshape(-1, 2) - cam.project(P, T)).max() < 1e-6


def test_plane_coordinates_agree_with_pointwise_backprojection():
    cam = camera()
    T = look_at((0.05, 0.02, 0.2), (0.0, 0.0, 0.0), roll_rad=1.0)
    x, y, valid = cam.plane_coordinates(T, np.eye(4))
    assert valid.all()
    rng = np.random.default_rng(4)
    uv = np.c_[rng.integers(0, 640, 30), rng.integers(0, 480, 30)].astype(float)
    ref = cam.backproject_to_height(uv, T, 0.0)
    got = np.c_[
        x[uv[:, 1].astype(int), uv[:, 0].astype(int)], y[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    ]
    # the dense map interpolates the inverse distortion: well under 0.05 px on the plate
    assert np.abs(got - ref[:, :2]).max() < 2e-5


def test_homography_maps_plane_points_like_projection_without_distortion():
    cam = camera(dist=(0, 0, 0, 0, 0))
    T = look_at((0.1, 0.1, 0.3), (0.0, 0.0, 0.0))
    plane = make_pose(rot_z(0.7), (0.01, -0.02, 0.0))
    H = cam.plane_homography(T, plane)
    xy = np.array([[0.0, 0.0], [0.02, -0.01], [-0.03, 0.015]])
    h = (H @ np.c_[xy, np.ones(3)].T).T
    uv = h[:, :2] / h[:, 2:]
    P = (plane @ np.c_[xy, np.zeros(3), np.ones(3)].T).T[:, :3]
    assert np.abs(uv - cam.project(P, T)).max() < 1e-9


def test_ray_parallel_or_behind_is_a_geometry_error():
    cam = camera()
    T = hover_pose()
    with pytest.raises(GeometryError):
        cam.backproject_to_height([[320.0, 240.0]], T, 0.5)  # the plane is above the camera
    _, ok = intersect_plane((0, 0, 1.0), [[1.0, 0.0, 0.0]], (0, 0, 0), (0, 0, 1))
    assert not ok[0]
    assert np.isnan(cam.project([[0.18, 0.0, 0.3]], T)).all()  # behind the camera


def test_rotvec_round_trip():
    for v in ([0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [math.pi - 1e-9, 0.0, 0.0], [0.0, 2.0, -1.0]):
        R = rotvec_to_matrix(v)
        assert np.allclose(R @ R.T, np.eye(3))
        assert np.allclose(rotvec_to_matrix(matrix_to_rotvec(R)), R, atol=1e-6)


def test_hand_eye_correction_recovers_a_known_camera_offset():
    cam = camera()
    fk_pose = hover_pose()
    true_corr = make_pose(rotvec_to_matrix([0.01, -0.015, 0.02]), (0.002, -0.0015, 0.001))
    true_pose = fk_pose @ true_corr
    # a known target: a 3x3 grid of dots on the agar around the plate centre
    g = np.array([(x, y) for x in (-0.02, 0.0, 0.02) for y in (-0.02, 0.0, 0.02)])
    P = np.c_[0.18 + g[:, 0], g[:, 1], np.full(len(g), 0.010)]
    seen = cam.project(P, true_pose)
    before = cam.backproject_to_height(seen, fk_pose, 0.010)
    assert np.linalg.norm(before - P, axis=1).mean() > 1e-3
    corr = HandEyeCorrection.estimate(cam, fk_pose, P, seen)
    assert corr.rms_error_m is not None and corr.rms_error_m < 1e-6
    after = cam.backproject_to_height(seen, corr.apply(fk_pose), 0.010)
    assert np.abs(after - P).max() < 1e-6
    # stored and loaded, it still applies the same correction
    again = HandEyeCorrection.from_dict(corr.to_dict())
    assert np.allclose(again.apply(fk_pose), corr.apply(fk_pose))


def test_hand_eye_with_one_point_is_a_translation_that_fixes_that_point():
    cam = camera()
    fk_pose = hover_pose()
    true_pose = fk_pose @ make_pose(None, (0.003, 0.0, 0.0))
    P = np.array([[0.19, 0.01, 0.010]])
    seen = cam.project(P, true_pose)
    corr = HandEyeCorrection.estimate(cam, fk_pose, P, seen)
    after = cam.backproject_to_height(seen, corr.apply(fk_pose), 0.010)
    assert np.abs(after - P).max() < 1e-6


def test_intrinsics_schema_round_trip_and_bad_values():
    cam = camera()
    intr = cam.to_intrinsics(rms_px=0.2)
    back = PinholeCamera.from_intrinsics(intr)
    assert back.K.tolist() == cam.K.tolist() and back.dist == cam.dist
    with pytest.raises(ValueError):
        PinholeCamera(640, 480, -1.0, 500.0, 320.0, 240.0)
    with pytest.raises(ValueError):
        PinholeCamera(640, 480, 500.0, 500.0, 320.0, 240.0, (0.1, 0.2, 0.3))
