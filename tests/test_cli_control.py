"""Stopping from the command line, and `--json` stdout holding only the JSON object.

`colonypick run` runs as a real subprocess against the orchestrator of tests/orchestrator's
harness (real Zenoh, real SQLite journal, the station doubles); Ctrl-C is a real SIGINT, the
terminal a real pseudo-terminal. `colonypick stop` halts the real firmware in simavr.
"""

from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import IO, Any

import pytest

from colonypick.schemas.arm import MoveReply, MoveRequest
from colonypick.services.common.bus import call
from colonypick.stack.supervisor import colonypick_argv
from tests.arm import conftest as arm_conftest
from tests.arm import test_service as arm_tests
from tests.arm.conftest import needs_toolchain
from tests.arm.test_service import K, state_where, states
from tests.conftest import run_cli, wait_for
from tests.orchestrator import test_runner as runner_tests
from tests.orchestrator.doubles import World
from tests.orchestrator.test_runner import COLONIES, Harness

# the fixtures of the runner's and the arm service's tests (the harness; the firmware in simavr)
harness = runner_tests.harness
built = arm_conftest.built
arm = arm_tests.arm

PICKING = ("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")


class Cli:
    """`colonypick ARGS` as a child process; its stderr read as it comes."""

    def __init__(self, *args: str, stdin: Any = subprocess.DEVNULL) -> None:
        self.proc = subprocess.Popen(
            colonypick_argv(*args), stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        self.err = ""
        assert self.proc.stderr is not None
        self._reader = threading.Thread(target=self._read, args=(self.proc.stderr,), daemon=True)
        self._reader.start()

    def _read(self, stream: IO[str]) -> None:
        while chunk := stream.read(1):
            self.err += chunk

    def finish(self, timeout_s: float = 60.0) -> tuple[int, str]:
        """Wait for the exit; the exit code and the whole stdout."""
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()
        rc = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=5)
        return rc, out


def _slow_run(harness: Any) -> Harness:
    return harness(World(colonies=list(COLONIES), move_s=0.15))  # type: ignore[no-any-return]


def _interrupt_once_picking(h: Harness, cli: Cli) -> int:
    """SIGINT the CLI once a colony is picked and the next is on its way; the picked count."""
    assert wait_for(lambda: h.status().counts.picked >= 1, timeout=60), cli.err
    assert "run " in cli.err and "started" in cli.err
    cli.proc.send_signal(signal.SIGINT)
    st = h.wait_state("PAUSED", timeout_s=30)
    assert st.reason == "paused by the operator"
    return st.counts.picked


def _holds(h: Harness, picked: int, for_s: float = 1.5) -> None:
    """Nothing moves while PAUSED: the picked count and the sampled points stay."""
    samples = len(h.world.samples)
    time.sleep(for_s)
    st = h.status()
    assert st.state == "PAUSED" and st.counts.picked == picked
    assert len(h.world.samples) == samples


def test_ctrl_c_without_a_terminal_pauses_the_run_says_how_to_go_on_and_exits_130(
    harness, router
):
    h = _slow_run(harness)
    cli = Cli("run", "--json", "--connect", router.endpoint, "--timeout", "120")
    picked = _interrupt_once_picking(h, cli)
    rc, out = cli.finish()
    assert rc == 130, cli.err
    assert "colonypick resume" in cli.err and "colonypick abort" in cli.err
    final = json.loads(out)  # the whole stdout is the one JSON object
    assert final["state"] == "PAUSED" and final["run_id"] == h.status().run_id
    assert final["picked"] == final["counts"]["picked"] <= picked
    _holds(h, picked)
    run_id = final["run_id"]

    # the commands take it from there
    r = run_cli("resume", "--json", "--connect", router.endpoint)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["state"] != "PAUSED"
    r = run_cli("pause", "--connect", router.endpoint)
    assert r.returncode == 0, r.stderr
    assert f"run {run_id}: PAUSED: paused by the operator" in r.stdout
    _holds(h, h.status().counts.picked, for_s=0.8)
    r = run_cli("abort", "--json", "--connect", router.endpoint)
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["state"] == "IDLE" and st["reason"] == "aborted by the operator"
    assert h.journal().run(run_id).state == "aborted"
    # no run left to pause or abort: a typed error, exit 1
    for action in ("pause", "abort"):
        r = run_cli(action, "--connect", router.endpoint)
        assert r.returncode == 1 and "not_ready" in r.stderr, r.stderr


def _on_a_terminal(router: Any) -> tuple[Cli, int]:
    master, slave = pty.openpty()
    cli = Cli("run", "--json", "--connect", router.endpoint, "--timeout", "120", stdin=slave)
    os.close(slave)
    return cli, master


def test_ctrl_c_on_a_terminal_pauses_then_a_aborts(harness, router):
    h = _slow_run(harness)
    cli, master = _on_a_terminal(router)
    try:
        picked = _interrupt_once_picking(h, cli)
        assert wait_for(lambda: "resume or abort? [r/a]" in cli.err, timeout=30), cli.err
        _holds(h, picked)
        os.write(master, b"a\n")
        rc, out = cli.finish()
    finally:
        os.close(master)
    assert rc == 130, cli.err
    final = json.loads(out)
    assert final["state"] == "IDLE" and final["reason"] == "aborted by the operator"
    assert h.journal().run(final["run_id"]).state == "aborted"
    assert final["picked"] == picked


def test_ctrl_c_on_a_terminal_then_r_resumes_and_a_second_ctrl_c_while_asking_aborts(
    harness, router
):
    h = _slow_run(harness)
    cli, master = _on_a_terminal(router)
    try:
        picked = _interrupt_once_picking(h, cli)
        assert wait_for(lambda: "resume or abort? [r/a]" in cli.err, timeout=30), cli.err
        os.write(master, b"r\n")
        assert wait_for(lambda: h.status().counts.picked > picked, timeout=30), cli.err
        cli.proc.send_signal(signal.SIGINT)  # pauses again
        h.wait_state("PAUSED", timeout_s=30)
        assert wait_for(lambda: cli.err.count("resume or abort? [r/a]") == 2, timeout=30)
        cli.proc.send_signal(signal.SIGINT)  # Ctrl-C while asking
        rc, out = cli.finish()
    finally:
        os.close(master)
    assert rc == 130, cli.err
    assert "aborting" in cli.err
    final = json.loads(out)
    assert final["state"] == "IDLE" and h.journal().run(final["run_id"]).state == "aborted"


def test_run_json_stdout_is_the_json_object_alone(harness, router):
    h = harness()
    r = run_cli("run", "--json", "--connect", router.endpoint, "--timeout", "60", timeout=120)
    assert r.returncode == 0, r.stderr
    final = json.loads(r.stdout)
    assert final["state"] == "DONE" and final["picked"] == 5 and final["resumed"] is False
    assert h.journal().counts(final["run_id"])["picked"] == 5
    assert "picking" in r.stderr and "started" in r.stderr  # progress and words on stderr


def test_control_commands_without_an_orchestrator_exit_2(router):
    for action in ("pause", "resume", "abort", "stop"):
        r = run_cli(action, "--connect", router.endpoint, "--timeout", "1")
        assert r.returncode == 2, (action, r.stderr)
        assert "does not answer" in r.stderr


@needs_toolchain
def test_stop_halts_the_arm_at_once(arm, session, router):
    # a slow move (6 s), stopped once the firmware reports it under way
    call(session, K.arm_move, MoveRequest(joints={"shoulder_pitch": -1.4}, duration_s=6.0,
         wait=False), MoveReply, 10)  # fmt: skip
    state_where(session, lambda st: st.moving and st.joints["shoulder_pitch"] < -0.2,
                "with the move under way")  # fmt: skip
    r = run_cli("stop", "--json", "--connect", router.endpoint)
    assert r.returncode == 0, r.stderr
    held = json.loads(r.stdout)["joints"]["shoulder_pitch"]
    assert -1.4 < held < -0.1  # stopped on its way, not at the target
    st = states(session, 0.3)[-1]
    assert not st.moving and st.stopped
    assert st.targets["shoulder_pitch"] == pytest.approx(held, abs=1e-3)
    r = run_cli("stop", "--connect", router.endpoint)
    assert r.returncode == 0 and r.stdout.startswith("arm stopped, holding: ")


def test_json_stdout_is_the_json_object_alone(router, tmp_path: Path):
    """Every cheap `--json` command: `json.loads` of the whole stdout."""
    assert run_cli("vision", "synth", "--n", "2", "--out", str(tmp_path / "s")).returncode == 0
    image = sorted((tmp_path / "s" / "images").iterdir())[0]
    commands = {
        "status": ["status", "--json", "--connect", router.endpoint],
        "vision segment": ["vision", "segment", str(image), "--json"],
        "vision eval": ["vision", "eval", "--images", str(tmp_path / "s" / "images"),
                        "--masks", str(tmp_path / "s" / "masks"), "--json"],
        "ik eval": ["ik", "eval", "--n", "20", "--json"],
    }  # fmt: skip
    for name, argv in commands.items():
        r = run_cli(*argv, timeout=180)
        assert r.returncode == 0, (name, r.stderr)
        assert isinstance(json.loads(r.stdout), dict), (name, r.stdout[:200])
    assert "colonies" in json.loads(run_cli(*commands["vision segment"]).stdout)


@needs_toolchain
def test_arm_selftest_json_stdout_is_the_json_object_alone(built):
    r = run_cli("arm", "selftest", "--sim", "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["passed"] is True
    assert "roundtrip_ms_median" in r.stderr  # the figures as text go to stderr


def test_zenoh_config_gives_the_endpoint_unless_connect_does_and_a_missing_file_is_named(
        tmp_path: Path):
    from colonypick.cli import build_parser
    from colonypick.secure import init
    from colonypick.services.common.args import bus_config
    from colonypick.services.common.config import ConfigError

    init(tmp_path, ["operator"], hosts=["jetson.lab"])
    parser = build_parser()
    op = str(tmp_path / "operator.json5")
    cfg = bus_config(parser.parse_args(["status", "--zenoh-config", op]))
    assert cfg.connect == ["tls/jetson.lab:7447"] and cfg.zenoh_config == op
    cfg = bus_config(parser.parse_args(["stop", "--zenoh-config", op, "--connect",
                                        "tls/localhost:7000"]))
    assert cfg.connect == ["tls/localhost:7000"]
    with pytest.raises(ConfigError, match=r"no such file: .*nope\.json5"):
        bus_config(parser.parse_args(["status", "--zenoh-config", str(tmp_path / "nope.json5")]))
    r = run_cli("pause", "--zenoh-config", str(tmp_path / "nope.json5"))
    assert r.returncode == 3 and "no such file" in r.stderr
