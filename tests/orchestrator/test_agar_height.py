"""A plate whose agar is not at z = 0: the picks land on the colonies, at the agar's height.

The doubles' world puts the agar at z = 0, where back-projecting onto z = 0 and onto the
configured agar height agree; here the colonies lie on agar 25 mm above the base, so a pick
point back-projected onto the wrong plane misses each colony by millimetres (scaled by
camera height / (camera height - 25 mm) about the optical axis), and a sample at the wrong depth
shows in the arm's target z.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np
import pytest

from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.common import Empty
from colonypick.schemas.orchestrator import RunReply, RunRequest, StatusReply
from colonypick.services.common.bus import call, open_session
from colonypick.services.common.service import Service
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.service import setup
from tests.conftest import wait_serving
from tests.orchestrator.doubles import Station, World, fk_point, orchestrator_yaml, pose_of

AGAR_Z = 0.025
SAMPLE_DEPTH = 0.0005
# far enough off the optical axis that the wrong plane moves each pick out of its colony
COLONIES = [(0.020, 0.012, 0.0012), (-0.018, 0.006, 0.0012), (0.006, -0.020, 0.0012)]


class RaisedAgar(Station):
    """The doubles, with the colonies rendered on agar at `AGAR_Z` instead of z = 0."""

    def capture(self, req: CaptureRequest) -> tuple[FrameHeader, bytes]:
        w = self.world
        with w.lock:
            joints = dict(w.joints)
        cam = w.camera
        img = np.full((cam.height, cam.width, 3), 40, np.uint8)
        T = pose_of(joints)
        depth = float(fk_point(joints)[2]) - AGAR_Z
        for x, y, r in w.colonies:
            uv = cam.project(np.array([[x, y, AGAR_Z]]), T)[0]
            cv2.circle(img, (round(uv[0]), round(uv[1])), max(1, round(r * cam.fx / depth)),
                       (230, 230, 230), -1, cv2.LINE_8)
        ok, png = cv2.imencode(".png", img)
        assert ok
        header = FrameHeader(
            seq=0, stamp=time.time(), width=cam.width, height=cam.height, encoding="image/png",
            source="sim", intrinsics=cam.to_intrinsics(), joints=joints,
        )  # fmt: skip
        return header, png.tobytes()


@pytest.fixture
def raised(router: Any, tmp_path: Any) -> Any:
    world = World(colonies=list(COLONIES))
    cfg = OrchestratorConfig.model_validate(orchestrator_yaml(
        tmp_path, router.endpoint, agar_z_m=AGAR_Z, sample_depth_m=SAMPLE_DEPTH,
        hover_joints={"base_yaw": 0.0, "shoulder_pitch": 0.0, "elbow_pitch": AGAR_Z + 0.15},
    ))  # fmt: skip
    doubles = open_session(router.client_config())
    station = RaisedAgar(doubles, world)
    client = open_session(router.client_config())
    orch_session = open_session(cfg.bus)
    svc = Service("orchestrator", orch_session, "local")
    setup(svc, cfg)
    svc.start()
    try:
        wait_serving(client, "local", "orchestrator")
        yield world, cfg, client, station.keys
    finally:
        svc.close()
        orch_session.close()
        station.close()
        client.close()
        doubles.close()


def _nearest(p: Any) -> tuple[int, float]:
    d = [float(np.hypot(p[0] - x, p[1] - y)) for x, y, _r in COLONIES]
    return int(np.argmin(d)), min(d)


def test_picks_on_raised_agar_land_on_each_colony_at_the_agar_height(raised: Any) -> None:
    world, cfg, client, keys = raised
    rep = call(client, keys.orchestrator_run, RunRequest(plate="raised"), RunReply, 5)
    deadline = time.monotonic() + 60
    while True:
        st = call(client, keys.orchestrator_status, Empty(), StatusReply, 5)
        if st.state in ("DONE", "FAULT") or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert st.state == "DONE" and st.counts.picked == len(COLONIES), st
    picks = Journal(cfg.journal_file()).picks(rep.run_id)
    # the target stored for each colony is on the agar, under its colony
    for p in picks:
        i, d = _nearest(p.target)
        assert d < COLONIES[i][2] / 2, (p.colony_id, p.target, d)
        assert p.target[2] == pytest.approx(AGAR_Z, abs=1e-6)
    # the arm aspirated once per colony, inside it, just under the raised surface
    assert len(world.samples) == len(COLONIES)
    assert sorted(_nearest(s)[0] for s in world.samples) == list(range(len(COLONIES)))
    for s in world.samples:
        i, d = _nearest(s)
        assert d < COLONIES[i][2] / 2, (s, d)
        assert s[2] == pytest.approx(AGAR_Z - SAMPLE_DEPTH, abs=1e-9)
