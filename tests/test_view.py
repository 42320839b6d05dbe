"""The live page in a real headless Chromium (Debian's, driven by Playwright) during a real
simulated run: `colonypick up --sim` (the firmware in simavr, the rendered camera, the U-Net, the
IK model) and `colonypick view`, both as a lab starts them.

Start from the page, the picked count rises, the overlay and the camera preview load, pause holds
the count, resume continues, abort ends the run, stop halts the arm, and no JavaScript error
shows in the console. The screenshot goes to COLONYPICK_VIEW_SCREENSHOT when set (the README's
is made so), else into the test's folder.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from colonypick.schemas.arm import ArmState
from colonypick.services.common.bus import BusConfig, BusError, Latest, open_session
from colonypick.stack.demo import station_config, wait_alive
from colonypick.stack.supervisor import STACK_SERVICES, colonypick_argv, free_port
from tests.orchestrator.test_stack import small_scene

CHROMIUM = Path("/usr/bin/chromium")
REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed")


def _session(port: int, up: subprocess.Popen[bytes], timeout_s: float = 60.0) -> object:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"], mode="client"))
        except BusError:
            assert up.poll() is None, f"up exited {up.returncode}"
            assert time.monotonic() < deadline, "the router never came up"
            time.sleep(0.5)


def _wait_http(url: str, view: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    import urllib.request

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        assert view.poll() is None, f"view exited {view.returncode}"
        assert time.monotonic() < deadline, "the view never answered"
        time.sleep(0.3)


def test_the_page_starts_watches_pauses_resumes_aborts_and_stops_a_real_run(
    tmp_path: Path,
) -> None:
    from playwright.sync_api import expect, sync_playwright

    from colonypick.sim.scene import load_scene

    scene_path = small_scene(tmp_path, 8)
    cfg = station_config(load_scene(scene_path), str(scene_path), tmp_path, str(tmp_path / "runs"))
    cfg["camera"] = {**cfg.get("camera", {}), "preview_hz": 4.0}
    station = tmp_path / "station.yaml"
    station.write_text(yaml.safe_dump(cfg))
    port, http = free_port(), free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    log = open(tmp_path / "up.log", "w")  # noqa: SIM115
    up = subprocess.Popen(
        colonypick_argv("up", "--sim", "--port", str(port), "--config", str(station)),
        cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
    )  # fmt: skip
    view: subprocess.Popen[bytes] | None = None
    errors: list[str] = []
    shot = Path(os.environ.get("COLONYPICK_VIEW_SCREENSHOT") or tmp_path / "view.png")
    try:
        session = _session(port, up)
        state = Latest(session, "colonypick/local/arm/state", ArmState)  # type: ignore[arg-type]
        wait_alive(session, "local", STACK_SERVICES, 240.0)
        view = subprocess.Popen(
            colonypick_argv("view", "--port", str(http), "--config", str(station),
                            "--connect", f"tcp/127.0.0.1:{port}"),
            cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )  # fmt: skip
        url = f"http://127.0.0.1:{http}/"
        _wait_http(url, view)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            t = page.get_by_test_id
            expect(t("state")).to_have_text("IDLE", timeout=30_000)
            # the camera's preview shows before any run
            page.wait_for_function(
                "document.querySelector('[data-testid=camera]').naturalWidth > 0", timeout=30_000
            )
            t("start").click()
            page.wait_for_function(
                "+document.querySelector('[data-testid=picked]').textContent >= 1",
                timeout=180_000,
            )
            page.wait_for_function(
                "document.querySelector('[data-testid=overlay]').naturalWidth > 0",
                timeout=30_000,
            )
            expect(t("marks").locator("circle").first).to_be_attached()
            assert t("events").locator("li").count() > 3
            assert page.locator(".well.used").count() >= 1
            # pause: the run holds at its next safe point; the count stays while it is paused
            t("pause").click()
            expect(t("state")).to_have_text("PAUSED", timeout=120_000)
            held = int(t("picked").text_content() or 0)
            page.screenshot(path=str(shot), full_page=True)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:  # a property over time: it must not change
                assert int(t("picked").text_content() or 0) == held
                assert t("state").text_content() == "PAUSED"
                time.sleep(0.2)
            t("resume").click()
            page.wait_for_function(
                f"+document.querySelector('[data-testid=picked]').textContent > {held}",
                timeout=180_000,
            )
            t("abort").click()
            expect(t("state")).to_have_text("IDLE", timeout=120_000)
            expect(t("reason")).to_contain_text("aborted")
            # stop: the arm holds at once, and says so on arm/state
            t("stop").click()
            expect(t("message")).to_contain_text("arm stopped", timeout=30_000)
            deadline = time.monotonic() + 10
            while not ((s := state.get()) and s[0].stopped):
                assert time.monotonic() < deadline, "arm/state never said stopped"
                time.sleep(0.1)
            # the finished run is listed with its record
            expect(t("runs").locator("a").first).to_be_attached(timeout=30_000)
            browser.close()
        state.close()
        session.close()  # type: ignore[attr-defined]
    finally:
        for p in (view, up):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=60)
        log.close()
    assert errors == [], errors
    assert shot.stat().st_size > 10_000
