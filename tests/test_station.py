"""`colonypick.Station` against real Zenoh on loopback: the orchestrator and service doubles."""

from __future__ import annotations

import logging
import os
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

import colonypick
from colonypick.schemas.arm import JointsReply, StopRequest
from colonypick.schemas.common import Point3
from colonypick.services.common.bus import open_session, serve
from colonypick.station import (
    BusError,
    NoReply,
    RemoteError,
    RunTimeout,
    Station,
    StationError,
)
from tests.conftest import ROOT, Router, colonypick_cmd, free_port
from tests.orchestrator.doubles import Station as Doubles
from tests.orchestrator.doubles import World
from tests.orchestrator.test_runner import COLONIES, Harness

T = TypeVar("T")


def _answered(fn: Callable[[], T], timeout_s: float = 10.0) -> T:
    """`fn()` once it stops raising NoReply: a fresh session learns of queryables a moment late."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return fn()
        except NoReply:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


@pytest.fixture
def harness(router: Router, tmp_path: Path) -> Iterator[Callable[..., Harness]]:
    """The orchestrator of tests/orchestrator/test_runner.py over doubles of the services."""
    made: list[Harness] = []

    def make(world: World | None = None, **cfg: Any) -> Harness:
        h = Harness(router, tmp_path, world or World(colonies=list(COLONIES)), **cfg)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


@pytest.fixture
def station(router: Router) -> Iterator[Station]:
    """A client of the test's router."""
    with Station(connect=router.endpoint, timeout_s=5.0) as st:
        yield st


def test_the_client_is_the_package_api_and_its_errors_are_the_bus_errors() -> None:
    from colonypick.services.common import bus

    assert colonypick.Station is Station
    assert colonypick.StationError is bus.CallError
    assert issubclass(colonypick.RemoteError, StationError) and colonypick.NoReply is bus.NoReply


def test_run_with_wait_picks_the_plate_and_returns_the_final_status(harness, station) -> None:
    h = harness()
    seen: list[Any] = []
    result = station.run(plate="p1", wait=True, timeout_s=60, on_status=seen.append)
    final = result.status
    assert final is not None and result.run_id == final.run_id and not result.resumed
    assert final.state == "DONE" and final.counts.picked == 5 and final.counts.failed == 0
    assert final.reason == "nothing found: all samples collected"
    assert h.journal().run(final.run_id).state == "done"
    assert seen and seen[-1] == final and all(s.run_id == final.run_id for s in seen)
    assert station.status().state == "DONE"
    names = {s["service"] for s in station.services()}
    assert "orchestrator" in names and {"camera", "vision", "ik", "arm"} <= names


def test_pause_resume_and_abort_drive_the_run_and_busy_is_a_typed_error(harness, station) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.15))
    started = station.run(plate="p2", wait=False)
    run_id = started.run_id
    assert started.status is None and not started.resumed
    assert isinstance(run_id, str) and station.status().run_id == run_id
    h.wait_state("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")
    station.pause()
    assert h.wait_state("PAUSED").reason == "paused by the operator"
    with pytest.raises(RemoteError) as exc:
        station.run(wait=False)
    assert exc.value.code == "busy" and isinstance(exc.value, StationError)
    station.resume()
    h.wait_state("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")
    station.abort()
    final = station.wait(run_id, timeout_s=30)
    assert final.state == "IDLE" and final.reason and final.run_id == run_id
    assert h.journal().run(run_id).state == "aborted"
    with pytest.raises(RemoteError) as exc:
        station.abort()  # nothing left to abort
    assert exc.value.code == "not_ready"


def test_nobody_answering_raises_no_reply_and_wait_gives_up(station) -> None:
    with pytest.raises(NoReply):
        station.status()
    with pytest.raises(NoReply):
        station.stop()
    with pytest.raises(RunTimeout) as exc:
        station.wait("no-such-run", timeout_s=0.5)
    assert exc.value.last is None and isinstance(exc.value, StationError)


def test_an_unfinished_run_is_resumed_with_a_warning_not_the_asked_one(
    harness, station, caplog
) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.05), auto_resume=False)
    first = station.run(plate="p1", wait=False)
    deadline = time.monotonic() + 20
    while station.status().counts.picked < 1:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    h.stop_orchestrator()  # mid-run: the run stays unfinished in the journal
    h.start_orchestrator()
    with caplog.at_level(logging.WARNING, logger="colonypick.station"):
        again = _answered(lambda: station.run(plate="p9", max_colonies=1, timeout_s=60))
    assert again.resumed and again.run_id == first.run_id
    assert again.status is not None and again.status.state == "DONE"
    assert again.status.counts.picked == 5  # the asked max_colonies=1 was not applied
    warned = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and first.run_id in warned[0].getMessage()
    assert '"plate":"p9"' in warned[0].getMessage()
    caplog.clear()
    fresh = station.run(plate="p3", wait=False)  # nothing unfinished now: a new run, no warning
    assert not fresh.resumed and fresh.run_id != first.run_id
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]
    station.wait(fresh.run_id, timeout_s=60)


def test_wait_without_a_timeout_notices_the_orchestrator_is_gone(harness, station) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.2))
    run_id = station.run(plate="p1", wait=False).run_id
    h.stop_orchestrator()  # it dies mid-run and nobody restarts it
    t0 = time.monotonic()
    with pytest.raises(NoReply, match="has not answered status") as exc:
        station.wait(run_id, gone_s=1.0)
    assert not isinstance(exc.value, RunTimeout)
    assert time.monotonic() - t0 < 10
    with pytest.raises(ValueError, match="gone_s"):
        station.wait(run_id, gone_s=0)


def test_solve_takes_one_point_or_many_and_refuses_other_shapes(
    router: Router, station: Station
) -> None:
    with open_session(router.client_config()) as session:
        doubles = Doubles(session, World(colonies=list(COLONIES)))
        try:
            one = _answered(lambda: station.solve(np.array([0.01, 0.02, 0.003])))
            assert len(one.results) == 1 and one.results[0].solution is not None
            assert len(station.solve((0.01, 0.02, 0.003)).results) == 1
            assert len(station.solve(Point3(x=0.01, y=0.02, z=0.003)).results) == 1
            many = station.solve(np.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0]]))
            assert len(many.results) == 2
            mixed = station.solve([Point3(x=0.01, y=0.0, z=0.0), Point3(x=0.02, y=0.0, z=0.0)])
            assert len(mixed.results) == 2
        finally:
            doubles.close()
    # refused here, before anything is sent: no service needed for these
    for bad in (np.zeros((2, 2)), [0.1, 0.2], np.zeros((1, 2, 3)), [], [[0.1, 0.2, 0.3], [0.1]],
                [(0.1, float("nan"), 0.0)], "xyz"):
        with pytest.raises(ValueError, match="points must be"):
            station.solve(bad)


def test_an_unreachable_router_is_a_bus_error() -> None:
    with pytest.raises(BusError):
        Station(connect=f"tcp/127.0.0.1:{free_port()}").open()


def test_capture_segment_solve_and_stop_return_the_schema_models(
    router: Router, station: Station, tmp_path: Path
) -> None:
    world = World(colonies=list(COLONIES))
    world.joints["elbow_pitch"] = 0.15  # the camera 15 cm above the agar, as at hover
    world.unreachable_near = (0.3, 0.0)
    stops: list[StopRequest] = []

    def stop(req: StopRequest) -> JointsReply:
        stops.append(req)
        return JointsReply(joints={"base_yaw": 0.0})

    with open_session(router.client_config()) as session:
        doubles = Doubles(session, world)
        stop_served = serve(session, doubles.keys.arm_stop, StopRequest, stop)
        try:
            frame = _answered(lambda: station.capture(decode=True))
            assert frame.header.encoding == "image/png" and frame.header.width == 640
            assert frame.image is not None and frame.image.shape == (480, 640, 3)

            path = tmp_path / "plate.png"
            path.write_bytes(frame.data)
            for image in (frame.data, path, frame.image):
                reply = _answered(lambda image=image: station.segment(image))
                assert (reply.width, reply.height) == (640, 480)
                assert len(reply.colonies) == len(COLONIES) and reply.n_pickable == len(COLONIES)

            sol = _answered(lambda: station.solve([(0.01, 0.02, 0.003)], tolerance_m=0.001))
            assert sol.results[0].solution is not None
            assert sol.results[0].solution.joints["shoulder_pitch"] == pytest.approx(0.02)
            with pytest.raises(RemoteError) as exc:
                station.solve(np.array([[0.3, 0.0, 0.0]]))
            assert exc.value.code == "unreachable"

            assert _answered(station.stop).joints == {"base_yaw": 0.0} and len(stops) == 1
        finally:
            stop_served.undeclare()
            doubles.close()


# the shared data folder sits beside the checkout (as in tests/vision/test_service.py)
PHOTO = ROOT.parent / "shared" / "data" / "colony_v1i_yolov8" / "Original_img" / "05.E.coli.jpg"


def test_segment_of_a_real_photo_by_the_real_vision_service(
    router: Router, station: Station, tmp_path: Path
) -> None:
    if not PHOTO.exists():
        pytest.skip(f"the shared photo {PHOTO} is not here")
    env = {**os.environ, "COLONYPICK_VISION__THREADS": "1"}
    log = tmp_path / "vision.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            colonypick_cmd("serve", "vision", "--connect", router.endpoint),
            env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            reply = _answered(lambda: station.segment(PHOTO, timeout_s=60), timeout_s=120)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    assert (reply.width, reply.height) == (500, 500), log.read_text()[-2000:]
    assert reply.dish is not None and len(reply.colonies) >= 20 and reply.n_pickable >= 10
