"""`colonypick router`, `query`, `status` and `schemas` as a user runs them, in real processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from colonypick.schemas.registry import all_models
from colonypick.services.common.bus import BusConfig, open_session
from tests.conftest import ROOT, colonypick_cmd, free_port, run_cli, wait_for, wait_serving

ECHO = Path(__file__).with_name("echo_service.py")


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.fixture
def cli_router():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        colonypick_cmd("router", "--listen", endpoint),
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening" in line, line
    yield endpoint
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0


@pytest.fixture
def echo_service(cli_router):
    proc = subprocess.Popen(
        [sys.executable, str(ECHO), cli_router],
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "READY"
    with open_session(BusConfig(connect=[cli_router])) as probe:
        wait_serving(probe, "local", "ik")
    yield proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


def test_query_exit_0_prints_the_reply(cli_router, echo_service):
    r = run_cli("query", "ik/echo", '{"text": "hi"}', "--connect", cli_router)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["text"] == "HI"


def test_query_exit_1_on_an_error_reply(cli_router, echo_service):
    r = run_cli("query", "ik/echo", '{"text": "fail"}', "--connect", cli_router)
    assert r.returncode == 1
    assert json.loads(r.stdout)["code"] == "busy"
    bad = run_cli("query", "ik/echo", "{oops", "--connect", cli_router)
    assert bad.returncode == 1 and json.loads(bad.stdout)["code"] == "invalid_request"
    ok = run_cli("query", "ik/echo", '{"text": "still here"}', "--connect", cli_router)
    assert ok.returncode == 0 and json.loads(ok.stdout)["text"] == "STILL HERE"


def test_query_exit_2_when_nobody_serves_the_key(cli_router):
    r = run_cli("query", "vision/info", "--connect", cli_router, "--timeout", "2")
    assert r.returncode == 2
    assert "no service" in r.stderr


def test_query_exit_3_when_it_cannot_connect():
    r = run_cli("query", "ik/info", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 3
    assert "cannot open" in r.stderr


def test_status_lists_a_service_with_its_info_and_drops_it_after_a_sigkill(
    cli_router, echo_service
):
    r = run_cli("status", "--json", "--connect", cli_router)
    assert r.returncode == 0, r.stderr
    services = json.loads(r.stdout.strip().splitlines()[-1])["services"]
    assert [s["service"] for s in services] == ["ik"]
    assert services[0]["pid"] == echo_service.pid
    assert services[0]["extra"] == {"kind": "echo"}

    echo_service.send_signal(signal.SIGKILL)
    echo_service.wait(timeout=5)

    import zenoh

    from colonypick.services.common.bus import BusConfig, zenoh_config

    with zenoh.open(zenoh_config(BusConfig(connect=[cli_router]))) as s:

        def gone() -> bool:
            return not list(s.liveliness().get("colonypick/local/alive/*", timeout=0.3))

        # the router drops a dead peer's token when its link closes (typically well under a
        # second); a generous deadline, not a wall-clock bound, decides the outcome on a loaded
        # machine
        assert wait_for(gone, timeout=15.0, interval=0.05)
    r = run_cli("status", "--json", "--connect", cli_router)
    assert json.loads(r.stdout.strip().splitlines()[-1])["services"] == []


def test_a_service_stops_cleanly_on_sigterm(cli_router, echo_service):
    echo_service.send_signal(signal.SIGTERM)
    assert echo_service.wait(timeout=10) == 0


def test_schemas_export_every_model_as_valid_json_schema(tmp_path):
    r = run_cli("schemas", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    models = all_models()
    for name in models:
        schema = json.loads((tmp_path / f"{name}.json").read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
    endpoints = json.loads((tmp_path / "endpoints.json").read_text())
    assert endpoints["ik/solve"] == {"request": "SolveRequest", "reply": "SolveReply"}


def test_serve_with_a_bad_config_exits_64_naming_the_field(tmp_path):
    bad = tmp_path / "station.yaml"
    bad.write_text("camera:\n  backnd: sim\n")
    r = run_cli("serve", "camera", "--config", str(bad))
    assert r.returncode == 64
    assert "backnd" in r.stderr
