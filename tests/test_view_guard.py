"""The view's HTTP guard (FastAPI's TestClient on the real app and a real bus session): another
site's page cannot press a button, a stranger without the token gets nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("fastapi")

from fastapi.testclient import TestClient

from colonypick.view.server import Hub, create_app

LOCAL = {"127.0.0.1:8080", "localhost:8080", "[::1]:8080"}


@pytest.fixture
def hub(session, tmp_path: Path):
    h = Hub(session, "local", tmp_path / "runs")
    yield h
    h.close()


def _post(c: TestClient, path: str, **headers: str):
    return c.post(path, content="{}", headers={"content-type": "application/json", **headers})


def test_another_sites_page_cannot_press_a_button_on_loopback(hub) -> None:
    c = TestClient(create_app(hub, None, LOCAL), base_url="http://127.0.0.1:8080")
    # a form of another site: text/plain needs no preflight, so it is refused as such
    r = c.post("/api/stop", content="{}", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    assert _post(c, "/api/stop", origin="http://evil.example").status_code == 403
    assert _post(c, "/api/run", origin="http://evil.example").status_code == 403
    # DNS rebinding: the page of evil.example resolved to 127.0.0.1
    rebound = TestClient(create_app(hub, None, LOCAL), base_url="http://evil.example:8080")
    assert rebound.get("/api/status").status_code == 403
    assert _post(rebound, "/api/stop").status_code == 403
    # the view's own page passes the guard (nothing serves arm/stop here: 503, not 403)
    ok = _post(c, "/api/stop", origin="http://127.0.0.1:8080")
    assert ok.status_code == 503, ok.text
    assert c.get("/").status_code == 200


def test_off_loopback_every_request_needs_the_token(hub) -> None:
    c = TestClient(create_app(hub, "s3cret-token"), base_url="http://10.0.0.5:8080")
    for path in ("/", "/static/app.js", "/api/status", "/api/runs", "/records/x/report.html"):
        assert c.get(path).status_code == 401, path
    assert _post(c, "/api/stop").status_code == 401
    assert c.get("/?token=wrong").status_code == 401
    assert c.get("/?token=%C3%A9").status_code == 401  # not ASCII: refused, not a crash
    first = c.get("/?token=s3cret-token")
    assert first.status_code == 200
    # the cookie carries it from then on (same-site: another site's page does not send it)
    assert "samesite=strict" in first.headers["set-cookie"].lower()
    assert c.get("/api/status").status_code == 200
