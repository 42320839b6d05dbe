"""`colonypick teach` in a real terminal (tmux) on the simulated arm (the firmware in simavr, the
real IK service): keys jog the tip, records land in the station file with its comments kept."""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from ruamel.yaml import YAML

from colonypick.services.common.bus import BusConfig, BusError, open_session
from colonypick.stack.demo import wait_alive
from colonypick.stack.supervisor import colonypick_argv, free_port
from colonypick.stack.teach import A1_TO_H12_M, PITCH_M, Taught, TeachError, write_station_file

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")

STATION = """\
# the bench by the window
bus:
  station: local
orchestrator:
  # where the source plate sits
  plate_center_m: [0.18, 0.0]
  agar_z_m: 0.010   # measured with a ruler
  aspirate_ul: 3.0
"""


def test_a1_and_h12_give_the_plates_origin_and_turn() -> None:
    for yaw in (0.0, math.pi / 3, -2.0):
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = -7 * PITCH_M, -11 * PITCH_M
        a1 = (0.06, 0.21, 0.012)
        h12 = (a1[0] + c * dx - s * dy, a1[1] + s * dx + c * dy, 0.013)
        out = Taught({"a1": a1, "h12": h12}).updates("plate-2")["destinations"]["plate-2"]
        assert out["kind"] == "plate96" and out["origin_m"] == [0.06, 0.21]
        assert math.isclose(math.remainder(out["yaw_rad"] - yaw, 2 * math.pi), 0, abs_tol=1e-4)
        assert out["z_m"] == pytest.approx(0.0125)
        # the layout the config builds from them puts H12 where it was touched
        from colonypick.services.orchestrator.config import DestinationConfig

        pts = DestinationConfig(**{k: v for k, v in out.items()}).points()
        assert math.dist(pts[95][:2], h12[:2]) < 1e-4
    with pytest.raises(TeachError, match="apart"):
        Taught({"a1": (0.0, 0.0, 0.0), "h12": (A1_TO_H12_M + 0.004, 0.0, 0.0)}).updates("p")


def test_writing_keeps_the_comments_and_every_other_field(tmp_path: Path) -> None:
    f = tmp_path / "station.yaml"
    f.write_text(STATION)
    write_station_file(f, {"agar_z_m": 0.0123, "destinations": {"plate-1": {"origin_m": [1, 2]}}})
    text = f.read_text()
    for comment in ("# the bench by the window", "# where the source plate sits",
                    "# measured with a ruler"):  # fmt: skip
        assert comment in text
    data = YAML(typ="safe").load(text)
    assert data["orchestrator"]["agar_z_m"] == 0.0123
    assert data["orchestrator"]["aspirate_ul"] == 3.0
    assert data["orchestrator"]["destinations"]["plate-1"]["origin_m"] == [1, 2]
    assert data["bus"] == {"station": "local"}


class Tmux:
    """One tmux server of its own (its own socket) running one command in a wide window."""

    def __init__(self, command: list[str], cwd: Path) -> None:
        self.sock = f"cp-teach-{uuid.uuid4().hex[:8]}"
        line = " ".join(_quote(a) for a in command) + "; echo EXIT=$?; sleep 60"
        self._tmux("new-session", "-d", "-x", "180", "-y", "30", "-c", str(cwd), line)

    def _tmux(self, *args: str) -> str:
        return subprocess.run(
            ["tmux", "-L", self.sock, *args], capture_output=True, text=True, check=True,
            timeout=30,
        ).stdout  # fmt: skip

    def screen(self) -> str:
        return self._tmux("capture-pane", "-p")

    def keys(self, *keys: str) -> None:
        self._tmux("send-keys", *keys)

    def wait_for(self, text: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            screen = self.screen()
            if text in screen:
                return screen
            time.sleep(0.1)
        raise AssertionError(f"never saw {text!r}; the screen:\n{self.screen()}")

    def close(self) -> None:
        subprocess.run(["tmux", "-L", self.sock, "kill-server"], capture_output=True, timeout=30)


def _quote(a: str) -> str:
    import shlex

    return shlex.quote(a)


def test_teach_jogs_the_simulated_arm_and_writes_what_it_touched(tmp_path: Path) -> None:
    station = tmp_path / "station.yaml"
    station.write_text(STATION)
    port = free_port()
    up = subprocess.Popen(
        colonypick_argv("up", "--sim", "--services", "ik,arm", "--port", str(port),
                        "--config", str(station)),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path,
        start_new_session=True,
    )  # fmt: skip
    tmux: Tmux | None = None
    try:
        deadline = time.monotonic() + 60
        while True:  # the router comes up first
            try:
                session = open_session(
                    BusConfig(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
                )
                break
            except BusError:
                assert up.poll() is None, f"up exited {up.returncode}"
                assert time.monotonic() < deadline, "the router never came up"
                time.sleep(0.5)
        try:
            wait_alive(session, "local", ("ik", "arm"), 120.0)
        finally:
            session.close()
        tmux = Tmux(
            colonypick_argv("teach", "--config", str(station), "--connect",
                            f"tcp/127.0.0.1:{port}"),
            tmp_path,
        )  # fmt: skip
        tmux.wait_for("press o")
        tmux.keys("Up")
        tmux.wait_for("press o first")  # no jog before the known start point
        tmux.keys("o")
        tmux.wait_for("at the start point")
        # 1 mm steps: +2 mm in x; 2 mm: +2 mm in y; record the plate centre
        tmux.keys("Up")
        tmux.wait_for("tip at (181.")
        tmux.keys("Up")
        tmux.wait_for("tip at (182.")
        tmux.keys("]")
        tmux.wait_for("step 2 mm")
        tmux.keys("Left")
        tmux.wait_for(", 2.0, ")
        tmux.keys("p")
        tmux.wait_for("recorded plate centre")
        # 10 mm steps down from 30 mm above the agar: on it; record the agar height
        tmux.keys("]")
        tmux.wait_for("step 5 mm")
        tmux.keys("]")
        tmux.wait_for("step 10 mm")
        for z in ("30.", "20.", "10."):
            tmux.keys("NPage")
            tmux.wait_for(f", {z}")
        tmux.keys("g")
        tmux.wait_for("recorded agar height")
        tmux.keys("w")
        tmux.wait_for("written to")
        tmux.keys("q")
        tmux.wait_for("EXIT=0")
    finally:
        if tmux is not None:
            tmux.close()
        os.killpg(up.pid, signal.SIGTERM)
        up.wait(timeout=60)
    text = station.read_text()
    assert "# where the source plate sits" in text and "# the bench by the window" in text
    orch = YAML(typ="safe").load(text)["orchestrator"]
    # FK of the joints the firmware reached: within the servo's resolution of the jogged point
    assert orch["plate_center_m"] == pytest.approx([0.182, 0.002], abs=6e-4)
    assert orch["agar_z_m"] == pytest.approx(0.010, abs=6e-4)
    assert orch["aspirate_ul"] == 3.0
