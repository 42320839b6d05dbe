"""Kinematics: the hand-written chain agrees with pytorch-kinematics; bad URDFs are typed errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from colonypick.services.ik.kinematics import Kinematics, KinematicsError, UrdfError
from tests.ik.conftest import ARMS, ROBOTS, kinematics


@pytest.mark.parametrize("name", list(ARMS))
def test_numpy_chain_matches_pytorch_kinematics(name: str, rng: np.random.Generator) -> None:
    kin = kinematics(name)
    assert kin.n == ARMS[name][2]
    q = kin.sample(300, rng)
    p_np = kin.fk(q)
    p_pk = kin.fk_torch(torch.as_tensor(q)).numpy()
    np.testing.assert_allclose(p_np, p_pk, atol=1e-7)
    # ... and the full-robot link poses agree too (tip rotation included).
    full = kin.to_full(q[:5])
    tip = kin.link_poses(full, [kin.tip_link])[kin.tip_link]
    p, rot = kin.fk_pose(q[:5])
    np.testing.assert_allclose(tip[:, :3, 3], p, atol=1e-7)
    np.testing.assert_allclose(tip[:, :3, :3], rot, atol=1e-6)


@pytest.mark.parametrize("name", list(ARMS))
def test_jacobian_matches_finite_differences(name: str, rng: np.random.Generator) -> None:
    kin = kinematics(name)
    q = kin.sample(8, rng)
    p, rot, jp, jw = kin.fk_jacobian(q)
    assert jp is not None and jw is not None
    eps = 1e-6
    for i in range(kin.n):
        dq = q.copy()
        dq[:, i] += eps
        p2, rot2, _, _ = kin.fk_jacobian(dq, with_jacobian=False)
        np.testing.assert_allclose((p2 - p) / eps, jp[:, :, i], atol=2e-5)
        # angular: dR R^T ~ skew(w) * eps
        w_skew = (rot2 - rot) @ rot.transpose(0, 2, 1) / eps
        w = np.stack([w_skew[:, 2, 1], w_skew[:, 0, 2], w_skew[:, 1, 0]], axis=1)
        np.testing.assert_allclose(w, jw[:, :, i], atol=2e-5)


def test_reference_arm_joints_masks_the_plunger() -> None:
    kin = kinematics("reference")
    assert kin.joint_names == [
        "base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch", "syringe_plunger",
    ]
    assert kin.chain_names == kin.joint_names[:4]
    assert kin.masked == ["syringe_plunger"]
    # Moving the plunger never moves the tip or the camera.
    a = kin.link_poses(np.array([0.1, 0.5, -0.2, 0.3, 0.0]))
    b = kin.link_poses(np.array([0.1, 0.5, -0.2, 0.3, 0.02]))
    for link in ("syringe_tip", "camera_optical"):
        np.testing.assert_allclose(a[link], b[link])
    assert not np.allclose(a["plunger"], b["plunger"])


def test_reference_arm_hover_pose_looks_straight_down_at_the_dish() -> None:
    """The hover joints documented in robots/README.md."""
    kin = kinematics("reference")
    poses = kin.link_poses(np.array([0.0, 0.1950, 0.0382, 0.5522, 0.0]))
    cam = poses["camera_optical"]
    np.testing.assert_allclose(cam[:3, 3], [0.180, 0.0, 0.170], atol=5e-4)
    assert cam[:3, 2] @ np.array([0.0, 0.0, -1.0]) > np.cos(np.radians(0.5))
    height_above_agar = cam[2, 3] - 0.010
    assert 0.150 <= height_above_agar <= 0.250


_LIM = '<limit lower="{lo}" upper="{hi}" effort="1" velocity="1"/>'
_BASE = """<robot name="t"><link name="a"/><link name="b"/>
<joint name="j" type="{type}"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>{limit}</joint>
</robot>"""


@pytest.mark.parametrize(
    ("text", "tip", "needle"),
    [
        ("", "b", "empty"),
        ("<robot name='x'><link name='a'", "b", "does not parse"),
        ("this is not xml", "b", "does not parse"),
        (_BASE.format(type="revolute", limit=_LIM.format(lo=-1, hi=1)), "nope", "no link"),
        (_BASE.format(type="fixed", limit=""), "b", "no movable joint"),
        (_BASE.format(type="revolute", limit=""), "b", "no limits"),
        (_BASE.format(type="prismatic", limit=_LIM.format(lo=1, hi=1)), "b", "limits"),
    ],
)
def test_bad_urdfs_are_typed_errors(text: str, tip: str, needle: str) -> None:
    with pytest.raises(UrdfError, match=needle) as info:
        Kinematics(text, tip)
    assert info.value.code == "invalid_request"


def test_missing_file_is_a_typed_error(tmp_path: Path) -> None:
    with pytest.raises(UrdfError, match="cannot read"):
        Kinematics.from_file(tmp_path / "none.urdf", "tip")


def test_continuous_joint_gets_a_full_turn() -> None:
    kin = Kinematics(_BASE.format(type="continuous", limit=""), "b")
    assert kin.lower[0] == pytest.approx(-np.pi) and kin.upper[0] == pytest.approx(np.pi)


def test_link_poses_rejects_unknown_links_and_wrong_lengths() -> None:
    kin = kinematics("reference")
    with pytest.raises(KinematicsError, match="no link"):
        kin.link_poses(np.zeros(5), ["elbow"])
    with pytest.raises(KinematicsError, match="expected 5 joints"):
        kin.link_poses(np.zeros(4))


def test_urdf_hash_changes_with_the_file() -> None:
    text = (ROBOTS / "reference_arm.urdf").read_text()
    a = Kinematics(text, "syringe_tip")
    b = Kinematics(text.replace('xyz="0 0 0.06"', 'xyz="0 0 0.07"'), "syringe_tip")
    assert a.urdf_sha256 != b.urdf_sha256
    assert np.linalg.norm(a.fk(np.zeros(4)) - b.fk(np.zeros(4))) == pytest.approx(0.01, abs=1e-9)
