"""`colonypick view`: a web page of a station, served by FastAPI, fed by the bus.

The server is one Zenoh client of the station (its own identity, `view`, under the access
control: it may start, pause, resume and abort a run and stop the arm, nothing else) and one
HTTP server (uvicorn). The page (`static/`: plain HTML, CSS and JavaScript, no build step, no
CDN) gets everything over one server-sent-event stream, `/api/stream`:

- `status`: the orchestrator's status, whenever it changes (asked at 4 Hz and after each event);
- `event`: each `orchestrator/events` sample as it arrives;
- `preview`: a counter, each time a `camera/preview` frame arrives (the page then loads
  `/api/preview.jpg?n=COUNTER`, the newest JPEG);
- `stations`: the stations whose orchestrator is alive.

The run's photo with its overlay, and past runs with their records, come from the journal and
the `runs_dir` of the station file, so they show where the view runs beside the orchestrator
(the usual place: the bench PC or the Jetson); elsewhere the page shows the live parts only.

HTTP access: bound to 127.0.0.1 by default. On another address (a phone on the lab network),
every request needs the token the command prints (in the address it prints; the page keeps it
in a same-site cookie), so a stranger on the network cannot press the buttons.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import secrets
import sqlite3
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import wraps
from pathlib import Path
from typing import Any, TypeVar

from fastapi import Request  # at module level: FastAPI resolves the handlers' annotations here

from colonypick.schemas.camera import FrameHeader
from colonypick.schemas.common import Empty
from colonypick.schemas.keys import PREFIX, Keys, parse_alive
from colonypick.schemas.orchestrator import (
    ControlRequest,
    Event,
    RunReply,
    RunRequest,
    StatusReply,
)
from colonypick.services.common import bus

logger = logging.getLogger(__name__)

_T = TypeVar("_T")


def _reading(default: Any) -> Callable[[Callable[..., _T]], Callable[..., _T]]:
    """A journal reader that answers `default` when SQLite fails mid-read (locked, gone)."""

    def wrap(fn: Callable[..., _T]) -> Callable[..., _T]:
        @wraps(fn)
        def read(*args: Any, **kw: Any) -> _T:
            try:
                return fn(*args, **kw)
            except sqlite3.Error as exc:
                logger.warning("reading the journal failed: %s", exc)
                return default

        return read

    return wrap

STATIC = Path(__file__).resolve().parent / "static"
STATUS_HZ = 4.0
EVENTS_KEPT = 200
COOKIE = "colonypick_view"
BUTTONS = ThreadPoolExecutor(max_workers=4, thread_name_prefix="view-button")


@dataclass
class StationFeed:
    """What the bus says about one station: status, events, the newest preview frame."""

    keys: Keys
    status: dict[str, Any] | None = None
    events: deque[tuple[int, dict[str, Any]]] = field(
        default_factory=lambda: deque(maxlen=EVENTS_KEPT)
    )  # (sequence number, event)
    events_n: int = 0
    preview: bytes | None = None
    preview_n: int = 0
    version: int = 0  # bumped on every change; the streams wait on it


class Hub:
    """The view's bus side: one session, feeds per station, and the calls the buttons make.

    Args:
        session: an open Zenoh session (the `view` identity on a secured station).
        station: the station shown first.
        runs_dir: the station's `runs_dir` (journal, records), where readable.
        journal_path: the journal file (default: `runs_dir/journal-<station>.sqlite`).
    """

    def __init__(
        self,
        session: Any,
        station: str,
        runs_dir: Path | None = None,
        journal_path: Path | None = None,
        layouts: dict[str, Any] | None = None,
    ) -> None:
        self.session = session
        self.layouts = layouts or {}
        self.station = station
        self.runs_dir = runs_dir
        self.journal_path = journal_path
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self.feeds: dict[str, StationFeed] = {}
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self.stations: list[str] = [station]
        self.feed(station)
        self._poller = threading.Thread(target=self._poll, name="view-status", daemon=True)
        self._poller.start()

    # feeds --------------------------------------------------------------------------------------

    def feed(self, station: str) -> StationFeed:
        """The feed of `station`, subscribed on first use."""
        with self._lock:
            if station in self.feeds:
                return self.feeds[station]
            f = StationFeed(Keys(station))
            self.feeds[station] = f
        sub = self.session.declare_subscriber
        self._subs.append(sub(f.keys.orchestrator_events, lambda s: self._on_event(f, s)))
        self._subs.append(sub(f.keys.camera_preview, lambda s: self._on_preview(f, s)))
        return f

    def _bump(self, f: StationFeed) -> None:
        f.version += 1
        self._changed.notify_all()

    def _on_event(self, f: StationFeed, sample: Any) -> None:
        try:
            ev = bus.decode_sample(sample, Event)[0]
        except Exception:  # a malformed sample is dropped, never shown
            logger.warning("dropped a malformed event on %s", sample.key_expr)
            return
        with self._lock:
            f.events_n += 1
            f.events.append((f.events_n, ev.model_dump(mode="json")))
            self._bump(f)

    def _on_preview(self, f: StationFeed, sample: Any) -> None:
        try:
            _, data = bus.decode_sample(sample, FrameHeader)
        except Exception:
            logger.warning("dropped a malformed preview on %s", sample.key_expr)
            return
        if not data or not data.startswith(b"\xff\xd8"):  # only JPEG goes to the page
            return
        with self._lock:
            f.preview, f.preview_n = bytes(data), f.preview_n + 1
            self._bump(f)

    def _poll(self) -> None:
        while not self._stop.wait(1.0 / STATUS_HZ):
            for name in list(self.feeds):
                self.refresh(name)
            self._scan_stations()

    def refresh(self, station: str) -> None:
        """Ask the station's status now; a change wakes the streams."""
        f = self.feed(station)
        try:
            st = bus.call(self.session, f.keys.orchestrator_status, Empty(), StatusReply, 2.0)
            status: dict[str, Any] | None = st.model_dump(mode="json")
        except Exception as exc:  # nobody answers: the page says so
            status = {"state": None, "error": str(exc)}
        with self._lock:
            if status != f.status:
                f.status = status
                self._bump(f)

    def _scan_stations(self) -> None:
        try:
            replies = self.session.liveliness().get(f"{PREFIX}/*/alive/orchestrator", timeout=1.0)
            found = set()
            for r in replies:
                ok = getattr(r, "ok", None)
                if ok is not None:
                    parsed = parse_alive(str(ok.key_expr))
                    if parsed:
                        found.add(parsed[0])
        except Exception:
            return
        names = sorted(found | {self.station})
        with self._lock:
            if names != self.stations:
                self.stations = names
                for f in self.feeds.values():
                    self._bump(f)

    def wait_change(self, station: str, seen: int, timeout_s: float) -> int:
        """Block until the feed of `station` has changed past `seen` (or the timeout)."""
        f = self.feed(station)
        with self._lock:
            self._changed.wait_for(lambda: f.version != seen or self._stop.is_set(), timeout_s)
            return f.version

    # what the buttons do -------------------------------------------------------------------------

    def start_run(self, station: str, fields: dict[str, Any]) -> dict[str, Any]:
        """`orchestrator/run` with the page's fields; the reply as JSON."""
        f = self.feed(station)
        req = RunRequest.model_validate(fields)
        rep = bus.call(self.session, f.keys.orchestrator_run, req, RunReply, 10.0)
        self.refresh(station)
        return rep.model_dump(mode="json")

    def control(self, station: str, action: str) -> dict[str, Any]:
        """`orchestrator/control`: pause, resume or abort."""
        f = self.feed(station)
        req = ControlRequest.model_validate({"action": action})
        rep = bus.call(self.session, f.keys.orchestrator_control, req, StatusReply, 10.0)
        self.refresh(station)
        return rep.model_dump(mode="json")

    def stop_arm(self, station: str) -> dict[str, Any]:
        """`arm/stop`: every servo holds where it is."""
        from colonypick.schemas.arm import JointsReply, StopRequest

        f = self.feed(station)
        rep = bus.call(self.session, f.keys.arm_stop, StopRequest(), JointsReply, 5.0)
        return rep.model_dump(mode="json")

    def layout(self, name: str) -> dict[str, Any] | None:
        """A destination's grid for the page: rows, columns and each slot's well name."""
        dest = self.layouts.get(name)
        if dest is None:
            return None
        names = dest.well_names()
        cols = 12 if dest.kind == "plate96" else (dest.cols if dest.slots is None else 6)
        return {"name": name, "kind": dest.kind, "cols": cols, "wells": names}

    # the journal, where it can be read -----------------------------------------------------

    def journal_file(self, station: str) -> Path | None:
        """The journal of `station` on this machine, or None."""
        if self.journal_path is not None and station == self.station:
            p = self.journal_path
        elif self.runs_dir is not None:
            p = self.runs_dir / f"journal-{station}.sqlite"
        else:
            return None
        return p if p.is_file() else None

    def journal(self, station: str) -> Any:
        """`station`'s journal opened read-only (a `Journal`), or None: none here, unreadable."""
        from colonypick.services.orchestrator.journal import Journal, JournalError

        path = self.journal_file(station)
        if path is None:
            return None
        try:
            return Journal(path, readonly=True)
        except JournalError as exc:
            logger.warning("the journal of %s cannot be read: %s", station, exc)
            return None

    @_reading([])
    def runs(self, station: str) -> list[dict[str, Any]]:
        """Past runs of `station` from its journal, newest first (empty when unreadable)."""
        journal = self.journal(station)
        if journal is None:
            return []
        with journal as j:
            out = []
            for r in reversed(j.runs()):
                c = j.counts(r.run_id)
                record = self.runs_dir is not None and (
                    self.runs_dir / r.run_id / "report.html"
                ).is_file()
                out.append({
                    "run_id": r.run_id, "state": r.state, "plate": r.request.get("plate"),
                    "picked": c["picked"], "planned": c["planned"], "created_s": r.created_s,
                    "record": f"/records/{r.run_id}/report.html" if record else None,
                })  # fmt: skip
            return out

    @_reading(None)
    def plan(self, station: str, run_id: str) -> dict[str, Any] | None:
        """The run's colonies and picks for the overlay (pixels), or None without a journal."""
        from colonypick.services.orchestrator.journal import JournalError

        journal = self.journal(station)
        if journal is None:
            return None
        with journal as j:
            try:
                run = j.run(run_id)
            except JournalError:
                return None
            picks = {p.colony_id: p for p in j.picks(run_id)}
            colonies = []
            for d in j.detections(run_id):
                p = picks.get(d.colony_id)
                colonies.append({
                    "id": d.colony_id, "u": d.pick_u, "v": d.pick_v,
                    "r": max(3.0, (d.area_px or 12.0) ** 0.5 * 0.6),
                    "selected": p is not None, "order": None if p is None else p.order_idx + 1,
                    "outcome": None if p is None else (p.outcome or p.phase),
                    "reason": (p.reason if p is not None else d.reason) or "",
                })  # fmt: skip
            has = _photo(run) is not None
            return {"run_id": run_id, "has_image": has, "colonies": colonies}

    @_reading(None)
    def image(self, station: str, run_id: str) -> Path | None:
        """The run's captured photo on this machine, or None."""
        from colonypick.services.orchestrator.journal import JournalError

        journal = self.journal(station)
        if journal is None:
            return None
        with journal as j:
            try:
                run = j.run(run_id)
            except JournalError:
                return None
        return _photo(run)

    def close(self) -> None:
        """Stop polling and undeclare the subscriptions."""
        self._stop.set()
        with self._lock:
            self._changed.notify_all()
        self._poller.join(timeout=2)
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()


def _photo(run: Any) -> Path | None:
    """A journal run's captured photo when it is on this machine."""
    p = Path(run.image_path) if run.image_path else None
    return p if p is not None and p.is_file() else None


def create_app(hub: Hub, token: str | None = None, hosts: set[str] | None = None) -> Any:
    """The FastAPI app of the page.

    Args:
        hub: the bus side.
        token: when set, asked of every request (query `token`, then the cookie).
        hosts: when set, the only `Host` headers answered (on loopback: a page of another site
            cannot reach the view through DNS rebinding).

    Every POST must be `application/json` (a form of another site cannot send it without a
    preflight the view never grants) and, when the browser names its `Origin`, come from the
    view's own: no other page open in the bench PC's browser can press a button.
    """
    from fastapi import FastAPI, HTTPException
    from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
    from fastapi.staticfiles import StaticFiles

    from colonypick.services.common.bus import RemoteError

    app = FastAPI(title="colonypick view", docs_url=None, redoc_url=None, openapi_url=None)

    @app.middleware("http")
    async def guard(request: Request, call_next: Any) -> Any:
        host = request.headers.get("host", "")
        if hosts is not None and host not in hosts:
            return JSONResponse({"error": f"this view does not answer for host {host!r}"},
                                status_code=403)  # fmt: skip
        if request.method not in ("GET", "HEAD"):
            kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
            if kind != "application/json":
                return JSONResponse({"error": "a POST must be application/json"},
                                    status_code=415)  # fmt: skip
            origin = request.headers.get("origin")
            if origin is not None and origin != f"http://{host}":
                return JSONResponse({"error": f"requests from {origin} are refused"},
                                    status_code=403)  # fmt: skip
        if token is None:
            return await call_next(request)
        given = request.query_params.get("token") or request.cookies.get(COOKIE) or ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            return JSONResponse({"error": "this page needs the token `colonypick view` printed"},
                                status_code=401)  # fmt: skip
        response = await call_next(request)
        if request.query_params.get("token"):
            response.set_cookie(COOKIE, token, httponly=True, samesite="strict")
        return response

    def station_of(request: Request) -> str:
        name = request.query_params.get("station") or hub.station
        if name not in hub.stations and name != hub.station:
            raise HTTPException(404, f"no live station {name!r}")
        return name

    async def blocking(fn: Any, *args: Any) -> Any:
        try:
            # the buttons' own threads: open streams waiting in the default pool never delay Stop
            return await asyncio.get_running_loop().run_in_executor(BUTTONS, lambda: fn(*args))
        except RemoteError as exc:
            raise HTTPException(409, f"{exc.error.code}: {exc.error.message}") from exc
        except bus.CallError as exc:
            raise HTTPException(503, str(exc)) from exc
        except ValueError as exc:  # a pydantic ValidationError of the page's fields
            raise HTTPException(422, str(exc)) from exc

    @app.get("/")
    async def index() -> Any:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    if hub.runs_dir is not None:  # also when the first run has not made the folder yet
        app.mount("/records", StaticFiles(directory=hub.runs_dir, html=True, check_dir=False),
                  name="records")  # fmt: skip

    @app.get("/api/stream")
    async def stream(request: Request) -> Any:
        name = station_of(request)
        f = hub.feed(name)

        async def events() -> Any:
            seen, last_event, sent_preview = -1, 0, -1
            sent_status: Any = None
            sent_stations: list[str] = []
            await asyncio.to_thread(hub.refresh, name)
            with hub._lock:  # a page that opens late gets the run's recent events
                last_event = max(0, f.events_n - 50)
            while not await request.is_disconnected():
                seen = await asyncio.to_thread(hub.wait_change, name, seen, 5.0)
                with hub._lock:
                    status, stations, preview_n = f.status, list(hub.stations), f.preview_n
                    new = [e for n, e in f.events if n > last_event]
                    last_event = f.events_n
                out: list[tuple[str, Any]] = []
                if stations != sent_stations:
                    out.append(("stations", {"stations": stations, "current": name}))
                    sent_stations = stations
                if status != sent_status:
                    out.append(("status", status))
                    sent_status = status
                out += [("event", e) for e in new]
                if preview_n != sent_preview and f.preview is not None:
                    out.append(("preview", {"n": preview_n}))
                    sent_preview = preview_n
                if not out:
                    yield ": keep-alive\n\n"
                for kind, data in out:
                    yield f"event: {kind}\ndata: {json.dumps(data)}\n\n"

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})  # fmt: skip

    @app.get("/api/status")
    async def status(request: Request) -> Any:
        name = station_of(request)
        await asyncio.to_thread(hub.refresh, name)
        return hub.feed(name).status

    @app.get("/api/preview.jpg")
    async def preview(request: Request) -> Any:
        f = hub.feed(station_of(request))
        if f.preview is None:
            raise HTTPException(404, "no preview frame yet")
        return Response(f.preview, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    @app.get("/api/layout/{name}")
    async def layout(name: str) -> Any:
        # a destination this view's station file does not name: no grid to draw
        return hub.layout(name) or {"name": name, "kind": None, "cols": 12, "wells": []}

    @app.get("/api/runs")
    async def runs(request: Request) -> Any:
        return await asyncio.to_thread(hub.runs, station_of(request))

    @app.get("/api/runs/{run_id}/plan")
    async def plan(run_id: str, request: Request) -> Any:
        out = await asyncio.to_thread(hub.plan, station_of(request), run_id)
        # not (yet) in a journal this view reads: nothing to draw, which is no error for the page
        return out or {"run_id": run_id, "has_image": False, "colonies": []}

    @app.get("/api/runs/{run_id}/image")
    async def image(run_id: str, request: Request) -> Any:
        p = await asyncio.to_thread(hub.image, station_of(request), run_id)
        if p is None:
            raise HTTPException(404, f"no photo of run {run_id} here")
        return FileResponse(p, headers={"Cache-Control": "no-store"})

    @app.post("/api/run")
    async def run(request: Request) -> Any:
        body = await request.json()
        if not isinstance(body, dict):
            raise HTTPException(422, "a JSON object of RunRequest fields")
        fields = {k: v for k, v in body.items() if v not in (None, "")}
        return await blocking(hub.start_run, station_of(request), fields)

    @app.post("/api/control/{action}")
    async def control(action: str, request: Request) -> Any:
        if action not in ("pause", "resume", "abort"):
            raise HTTPException(404, f"no action {action!r}")
        return await blocking(hub.control, station_of(request), action)

    @app.post("/api/stop")
    async def stop(request: Request) -> Any:
        return await blocking(hub.stop_arm, station_of(request))

    return app


def new_token() -> str:
    """A random token for the page's address (off loopback)."""
    return secrets.token_urlsafe(18)
