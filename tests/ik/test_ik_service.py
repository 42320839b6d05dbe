"""ik/solve, ik/fk and ik/info over a real Zenoh router, served by `colonypick serve ik`'s code."""

from __future__ import annotations

import argparse
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from colonypick.schemas.common import Empty, Point3, ServiceInfo
from colonypick.schemas.ik import Approach, FKReply, FKRequest, IKInfo, SolveReply, SolveRequest
from colonypick.schemas.keys import Keys
from colonypick.services.common.bus import RemoteError, call
from colonypick.services.ik import service as ik_service
from tests.conftest import Router, wait_for, wait_serving

KEYS = Keys("local")


def quat_to_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_quaternions_of_random_rotations_round_trip() -> None:
    from colonypick.services.ik.service import quaternion_xyzw

    rng = np.random.default_rng(0)
    mats = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
            np.eye(3)]
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        mats.append(q * np.sign(np.linalg.det(q)))
    for m in mats:
        q = quaternion_xyzw(m)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quat_to_matrix(tuple(q)), m, atol=1e-9)
HOVER = {"base_yaw": 0.0, "shoulder_pitch": 0.1950, "elbow_pitch": 0.0382, "wrist_pitch": 0.5522}


@pytest.fixture
def ik_running(router: Router, session: zenoh.Session, tiny_models: dict[str, Path],
               monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """`serve ik` (its `main`) in a thread, with the tiny reference model."""
    monkeypatch.setenv("COLONYPICK_IK__MODEL", str(tiny_models["reference"]))
    args = argparse.Namespace(
        config=None, connect=[router.endpoint], listen=None, station="local", mode="client"
    )
    services: list[object] = []
    # wrap the run_service that main() calls to get the Service.
    real = ik_service.run_service

    def run(name, cfg, setup, ready=None):
        return real(name, cfg, setup, ready=lambda s, _handlers: services.append(s))

    monkeypatch.setattr(ik_service, "run_service", run)
    rc: list[int] = []
    thread = threading.Thread(target=lambda: rc.append(ik_service.main(args)), daemon=True)
    thread.start()
    assert wait_for(lambda: bool(services) or bool(rc), timeout=30), "ik did not start"
    assert not rc, f"ik exited with {rc}"
    wait_serving(session, "local", "ik")
    try:
        yield
    finally:
        services[0].stop_event.set()  # type: ignore[attr-defined]
        thread.join(timeout=10)
    assert rc == [0]


def test_solve_returns_checked_joints(ik_running: None, session: zenoh.Session) -> None:
    req = SolveRequest(targets=[Point3(x=0.18, y=0.0, z=0.01), Point3(x=0.17, y=0.02, z=0.03)],
                       approach=Approach())
    reply = call(session, KEYS.ik_solve, req, SolveReply, timeout_s=10)
    assert len(reply.results) == 2
    for res in reply.results:
        sol = res.solution
        assert sol is not None and res.error is None
        assert sorted(sol.joints) == ["base_yaw", "elbow_pitch", "shoulder_pitch", "wrist_pitch"]
        assert sol.error_m <= 1e-4
        assert sol.approach_error_rad is not None and sol.approach_error_rad <= 0.035
        assert np.linalg.norm(
            np.subtract(sol.reached.as_tuple(), res.target.as_tuple())
        ) == pytest.approx(sol.error_m, abs=1e-12)
        # The same joints through ik/fk land on the target.
        fk = call(session, KEYS.ik_fk, FKRequest(joints=sol.joints, links=["syringe_tip"]),
                  FKReply, timeout_s=10)
        pos = fk.poses["syringe_tip"].position
        assert np.linalg.norm(np.subtract(pos, res.target.as_tuple())) <= 1e-4


def test_unreachable_is_a_typed_error_and_partial_results_on_request(
    ik_running: None, session: zenoh.Session
) -> None:
    far = Point3(x=0.6, y=0.0, z=0.01)
    near = Point3(x=0.18, y=0.0, z=0.01)
    with pytest.raises(RemoteError) as info:
        call(session, KEYS.ik_solve, SolveRequest(targets=[near, far]), SolveReply, timeout_s=10)
    assert info.value.error.code == "unreachable"
    assert info.value.error.details is not None and info.value.error.details["indices"] == [1]
    reply = call(session, KEYS.ik_solve, SolveRequest(targets=[near, far], allow_partial=True),
                 SolveReply, timeout_s=10)
    assert reply.results[0].solution is not None
    assert reply.results[1].solution is None
    assert reply.results[1].error is not None and reply.results[1].error.code == "unreachable"


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b'{"targets": [{"x": NaN, "y": 0, "z": 0}]}', "invalid_request"),
        (b'{"targets": [{"x": 1e999, "y": 0, "z": 0}]}', "invalid_request"),
        (b'{"targets": [{"x": 0.18, "y": 0, "z": 0.01, "frame": "camera"}]}', "invalid_request"),
        (b'{"targets": []}', "invalid_request"),
        (b'{"targets": [{"x": 0.18, "y": 0, "z": 0.01}], "tip": "camera_optical"}',
         "invalid_request"),
        (b'{"targets": [{"x": 0.18, "y": 0, "z": 0.01}], "near": {"elbow": 0.1}}',
         "invalid_request"),
        (b'{"targets": [{"x": 0.18, "y": 0, "z": 0.01}], "near": {"base_yaw": 0.1}}',
         "invalid_request"),
        (b"not json", "invalid_request"),
    ],
)
def test_bad_requests_get_typed_errors_and_the_service_keeps_serving(
    ik_running: None, session: zenoh.Session, payload: bytes, code: str
) -> None:
    import json

    replies = list(session.get(KEYS.ik_solve, payload=payload, timeout=10))
    assert len(replies) == 1 and replies[0].err is not None
    err = json.loads(bytes(replies[0].err.payload.to_bytes()))
    assert err["code"] == code and err["message"]
    ok = call(session, KEYS.ik_solve, SolveRequest(targets=[Point3(x=0.18, y=0.0, z=0.01)]),
              SolveReply, timeout_s=10)
    assert ok.results[0].solution is not None


def test_near_keeps_consecutive_answers_close(ik_running: None, session: zenoh.Session) -> None:
    path = [Point3(x=0.19, y=0.01, z=0.025 - 0.001 * i) for i in range(15)]
    start = {"base_yaw": 0.05, "shoulder_pitch": 0.9, "elbow_pitch": -0.1, "wrist_pitch": 0.0,
             "syringe_plunger": 0.01}
    reply = call(session, KEYS.ik_solve, SolveRequest(targets=path, near=start,
                 approach=Approach()), SolveReply, timeout_s=20)
    joints = np.array([[r.solution.joints[n] for n in HOVER] for r in reply.results
                       if r.solution is not None])
    assert len(joints) == 15
    assert np.degrees(np.abs(np.diff(joints, axis=0))).max() < 2.0


def test_fk_reports_the_tip_and_the_camera(ik_running: None, session: zenoh.Session) -> None:
    fk = call(session, KEYS.ik_fk, FKRequest(joints=HOVER), FKReply, timeout_s=10)
    assert set(fk.poses) == {"syringe_tip", "camera_optical"}
    cam = fk.poses["camera_optical"]
    m = np.array(cam.matrix)
    np.testing.assert_allclose(m[:3, 3], cam.position)
    np.testing.assert_allclose(cam.position, [0.18, 0.0, 0.17], atol=5e-4)
    # quaternion (x, y, z, w) and matrix describe the same rotation
    np.testing.assert_allclose(quat_to_matrix(cam.quaternion_xyzw), m[:3, :3], atol=1e-9)
    assert m[2, 2] < -0.999  # looking straight down
    with pytest.raises(RemoteError) as info:
        call(session, KEYS.ik_fk, FKRequest(joints=HOVER, links=["nope"]), FKReply, timeout_s=10)
    assert info.value.error.code == "invalid_request"
    with pytest.raises(RemoteError):
        call(session, KEYS.ik_fk, FKRequest(joints={"elbow": 1.0}), FKReply, timeout_s=10)


def test_info_describes_the_robot(ik_running: None, session: zenoh.Session) -> None:
    info = call(session, KEYS.info("ik"), Empty(), ServiceInfo, timeout_s=10)
    ik = IKInfo.model_validate(info.extra)
    assert ik.robot == "colonypick_reference_arm" and ik.tip_link == "syringe_tip"
    assert [j.name for j in ik.joints][:4] == list(HOVER)
    assert [j.masked for j in ik.joints] == [False, False, False, False, True]
    assert "camera_optical" in ik.links and ik.metrics["raw_error_mm_median"] > 0
