"""`Station`: the Python client of one colonypick station (a notebook's way in).

One `Station` holds one Zenoh session to the station's router and calls its services with the
message models of `colonypick.schemas`: `status()`, `services()`, `run()`, `wait()`, `pause()`,
`resume()`, `abort()`, `stop()`, `capture()`, `segment()`, `solve()`. Every method returns the reply
model and raises the bus's typed errors, all of them `StationError` (the bus's `CallError`):

- `RemoteError`: the service answered with a typed error; `.code` is its `ErrorCode`;
- `NoReply`: nobody serves the key (the service is down or not started);
- `CallTimeout`: a service matched the key but did not answer in time (`RunTimeout` for `wait`).

Opening the session raises `BusError` when the router cannot be reached. The `colonypick` command
(`status`, `run`, `demo`) goes through this same client.

Example (a stack running, e.g. `colonypick up --sim` in another terminal)::

    from colonypick import Station

    with Station(connect="tcp/127.0.0.1:7447") as station:
        print(station.status().state)
        result = station.run(plate="plate-1", max_colonies=3)
        print(result.run_id, result.status.counts.picked, "picked")
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from pydantic import BaseModel

from colonypick.schemas.arm import JointsReply, StopRequest
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.common import Empty, Point3, ServiceInfo
from colonypick.schemas.ik import SolveReply, SolveRequest
from colonypick.schemas.keys import Keys, parse_alive
from colonypick.schemas.orchestrator import (
    ControlRequest,
    DestinationsReply,
    DestinationsRequest,
    RunReply,
    RunRequest,
    StatusReply,
)
from colonypick.schemas.vision import SegmentReply, SegmentRequest
from colonypick.services.common.bus import (
    BusConfig,
    BusError,
    CallError,
    CallTimeout,
    NoReply,
    RemoteError,
    call,
    call_blob,
    open_session,
)

if TYPE_CHECKING:
    from typing import TypeAlias

    import numpy as np
    import zenoh

    Points: TypeAlias = (
        Point3 | Sequence[Point3] | Sequence[float] | Sequence[Sequence[float]] | np.ndarray
    )
    """One target or many: a `Point3`, an (x, y, z) triple, a sequence of them, an (N, 3) array."""

__all__ = [
    "BusError",
    "CallError",
    "CallTimeout",
    "Frame",
    "NoReply",
    "RemoteError",
    "RunResult",
    "RunTimeout",
    "Station",
    "StationError",
    "live_services",
    "run_ended",
]

StationError = CallError
"""Base of every failed call of a `Station` (the bus's `CallError`)."""

Rep = TypeVar("Rep", bound=BaseModel)

logger = logging.getLogger(__name__)

# A status query while the orchestrator restarts may hang until its timeout; short polls keep
# `wait` responsive to the end of the run.
_STATUS_POLL_TIMEOUT_S = 3.0


class RunTimeout(CallTimeout):
    """`wait` gave up before the run ended; `.last` is the newest status of the run, if any."""

    def __init__(self, message: str, last: StatusReply | None) -> None:
        super().__init__(message)
        self.last = last


@dataclass(frozen=True)
class RunResult:
    """What `Station.run` did: which run, whether it was resumed, and how it ended.

    Attributes:
        run_id: the journal id of the run.
        resumed: the orchestrator resumed its unfinished run instead of starting the asked one
            (the request's `plate`, `strategy`, `destination` and `max_colonies` were not applied).
        status: the run's final `StatusReply` when `run` waited; None with `wait=False`.
    """

    run_id: str
    resumed: bool
    status: StatusReply | None = None


@dataclass
class Frame:
    """One camera frame: its header, the encoded bytes, and the decoded image if asked for.

    Attributes:
        header: the `FrameHeader` (size, encoding, intrinsics, joints at exposure).
        data: the encoded image (`header.encoding`, JPEG or PNG).
        image: the decoded image as an RGB `uint8` array (height, width, 3), or None.
    """

    header: FrameHeader
    data: bytes
    image: np.ndarray | None = None


def run_ended(status: StatusReply) -> bool:
    """Whether `status` is the end of its run: DONE, FAULT, or IDLE with a reason (aborted)."""
    return status.state in ("DONE", "FAULT") or (status.state == "IDLE" and bool(status.reason))


def live_services(
    session: zenoh.Session, station: str, timeout_s: float = 1.0
) -> list[dict[str, Any]]:
    """Each live service of `station` (from liveliness tokens) with its `<service>/info`.

    An entry is `{"service", "station", "alive": True, ...ServiceInfo fields}`, or with
    `info_error` when the service holds a token but does not answer `info`.
    """
    names: list[tuple[str, str]] = []
    for reply in session.liveliness().get(Keys(station).alive_all, timeout=timeout_s):
        if reply.ok is not None:
            parsed = parse_alive(str(reply.ok.key_expr))
            if parsed and parsed not in names:
                names.append(parsed)
    out: list[dict[str, Any]] = []
    for st, name in sorted(names):
        entry: dict[str, Any] = {"service": name, "station": st, "alive": True}
        try:
            info = call(session, Keys(st).info(name), Empty(), ServiceInfo, timeout_s=timeout_s)
            entry.update(info.model_dump(exclude={"schema_version"}))
        except CallError as exc:
            entry["info_error"] = str(exc)
        out.append(entry)
    return out


def _bus_config(connect: str | Sequence[str] | BusConfig, station: str | None) -> BusConfig:
    if isinstance(connect, BusConfig):
        return connect if station is None else connect.model_copy(update={"station": station})
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    return BusConfig(connect=endpoints, station=station or "local")


def _image_bytes(image: bytes | str | Path | np.ndarray) -> bytes:
    if isinstance(image, bytes | bytearray | memoryview):
        return bytes(image)
    if isinstance(image, str | Path):
        return Path(image).read_bytes()
    try:
        import cv2
    except ImportError as exc:
        raise ImportError(
            "segmenting an array needs OpenCV to encode it: pip install 'colonypick[camera]', "
            "or pass the image file's bytes or path"
        ) from exc
    # arrays in this API are RGB (as `capture(decode=True)` returns them); OpenCV writes BGR
    array = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, png = cv2.imencode(".png", array)
    if not ok:
        raise ValueError(f"cannot encode an array of shape {image.shape} as PNG")
    return bytes(png.tobytes())


def _targets(
    points: Points,
) -> list[Point3]:
    """`points` as a list of `Point3`: one point or many, refused with a ValueError otherwise."""
    import numpy as np

    if isinstance(points, Point3):
        return [points]
    if isinstance(points, Sequence) and points and all(isinstance(p, Point3) for p in points):
        return list(points)  # type: ignore[arg-type]
    what = "points must be one (x, y, z) triple [m] or a sequence or (N, 3) array of them"
    try:
        rows = np.atleast_2d(np.asarray(points, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: {exc}") from None
    if rows.ndim != 2 or rows.shape[1] != 3 or rows.shape[0] == 0:
        raise ValueError(f"{what}; got shape {np.asarray(points).shape}")
    if not np.isfinite(rows).all():
        raise ValueError("points must be finite")
    return [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in rows]


class Station:
    """The client of one station: its services, called with the schema models.

    Args:
        connect: the router's endpoint (`"tcp/192.168.1.10:7447"`), a list of endpoints, or a
            whole `BusConfig` (TLS, mode, a Zenoh config file).
        station: the station name in every key; None takes the `BusConfig`'s (else `"local"`).
        timeout_s: how long each call waits for its reply [s].

    The session opens on `with Station(...)` or `open()` (or the first call) and closes on leaving
    the block or `close()`.

    Example::

        from colonypick import Station

        with Station(connect="tcp/127.0.0.1:7447") as station:
            run_id = station.run(plate="plate-1", wait=False).run_id
            station.pause()
            station.resume()
            final = station.wait(run_id, timeout_s=600)
    """

    def __init__(
        self,
        connect: str | Sequence[str] | BusConfig = "tcp/127.0.0.1:7447",
        station: str | None = None,
        timeout_s: float = 10.0,
    ) -> None:
        """Configure the client; nothing is opened yet (see the class docstring)."""
        if not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        self.config = _bus_config(connect, station)
        self.keys = Keys(self.config.station)
        self.timeout_s = timeout_s
        self._session: zenoh.Session | None = None

    # session ---------------------------------------------------------------------------------

    @property
    def station(self) -> str:
        """The station name in every key."""
        return self.config.station

    @property
    def session(self) -> zenoh.Session:
        """The open Zenoh session (opened on first use)."""
        if self._session is None:
            self.open()
        assert self._session is not None
        return self._session

    def open(self) -> Station:
        """Open the Zenoh session (once); raises `BusError` when the router is unreachable."""
        if self._session is None:
            self._session = open_session(self.config)
        return self

    def close(self) -> None:
        """Close the session; the next call opens a new one."""
        if self._session is not None:
            session, self._session = self._session, None
            session.close()

    def __enter__(self) -> Station:
        """Open the session."""
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        """Close the session."""
        self.close()

    def __repr__(self) -> str:
        """The station and where it connects."""
        return f"Station(connect={self.config.connect!r}, station={self.station!r})"

    def _call(self, key: str, request: BaseModel, reply: type[Rep], timeout_s: float | None) -> Rep:
        return call(self.session, key, request, reply, timeout_s=timeout_s or self.timeout_s)

    # orchestrator ----------------------------------------------------------------------------

    def status(self, timeout_s: float | None = None) -> StatusReply:
        """The orchestrator's state, current run and counts."""
        return self._call(self.keys.orchestrator_status, Empty(), StatusReply, timeout_s)

    def services(self, timeout_s: float = 1.0) -> list[dict[str, Any]]:
        """The live services of the station with their info, as `colonypick status` lists them."""
        return live_services(self.session, self.station, timeout_s)

    def start_run(self, timeout_s: float | None = None, **fields: Any) -> RunReply:
        """Start a run (or resume the unfinished one) and return the orchestrator's `RunReply`.

        `fields` are those of `RunRequest`: `plate`, `strategy`, `destination`, `max_colonies`,
        `select`, `dry_run`.
        """
        request = RunRequest(**fields)
        reply = self._call(self.keys.orchestrator_run, request, RunReply, timeout_s)
        if reply.resumed:
            # the orchestrator finishes a crashed or stopped run before it starts another
            logger.warning(
                "the orchestrator resumed its unfinished run %s instead of starting a new one; "
                "the request (%s) was not applied: wait for it or abort() it, then run again",
                reply.run_id, request.model_dump_json(exclude={"schema_version"}),
            )  # fmt: skip
        return reply

    def run(
        self,
        *,
        wait: bool = True,
        timeout_s: float | None = None,
        on_status: Callable[[StatusReply], None] | None = None,
        **fields: Any,
    ) -> RunResult:
        """Start a picking run; with `wait` (the default), wait for its end.

        When the orchestrator holds an unfinished run (it crashed or was stopped mid-run), it
        resumes that run instead of starting the asked one: the result says so (`resumed`), a
        warning is logged, and the asked `fields` are not applied.

        Args:
            wait: wait for the run to end (`RunResult.status` is its final status); False returns
                as soon as the run has started.
            timeout_s: with `wait`, give up after this long [s] (`RunTimeout`); None waits on
                while the orchestrator answers (see `wait`).
            on_status: with `wait`, called with each new status of the run (a progress display).
            **fields: the `RunRequest` fields: `plate`, `strategy` ("inscribed" | "centroid"),
                `destination` (a destination's name, None for the default), `max_colonies`,
                `dry_run` (plan and record, pick nothing).

        Raises:
            RemoteError: the orchestrator refused (`busy`: a run is in progress).
            RunTimeout: `timeout_s` passed first.
            NoReply: the orchestrator does not answer (see `wait`).

        Example::

            with Station(connect="tcp/127.0.0.1:7447") as station:
                result = station.run(plate="plate-1", on_status=print)
                assert not result.resumed and result.status.state == "DONE"
        """
        reply = self.start_run(**fields)
        if not wait:
            return RunResult(reply.run_id, reply.resumed)
        final = self.wait(reply.run_id, timeout_s=timeout_s, on_status=on_status)
        return RunResult(reply.run_id, reply.resumed, final)

    def wait(
        self,
        run_id: str,
        timeout_s: float | None = None,
        on_status: Callable[[StatusReply], None] | None = None,
        poll_s: float = 0.25,
        gone_s: float = 30.0,
    ) -> StatusReply:
        """Poll the orchestrator's status until run `run_id` ends; return its final status.

        A run ends DONE, FAULT, or IDLE with a reason (aborted). No status for a while is expected
        while the orchestrator restarts (it resumes from its journal), so failed status calls are
        tolerated for `gone_s` in a row; longer, the orchestrator is taken to be gone, even
        without a `timeout_s`. `on_status` sees each changed status.

        Args:
            run_id: the run to wait for (`RunResult.run_id`, `RunReply.run_id`).
            timeout_s: give up after this long [s]; None: no limit while the orchestrator answers.
            on_status: called with each changed status of the run.
            poll_s: the pause between status calls [s].
            gone_s: how long the status may go unanswered before `NoReply` [s].

        Raises:
            RunTimeout: `timeout_s` passed first; `.last` holds the newest status of the run.
            NoReply: no status reply for `gone_s` (the orchestrator died or the link is down).
        """
        if not gone_s > 0:
            raise ValueError("gone_s must be > 0")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        last: StatusReply | None = None
        answered = time.monotonic()
        while deadline is None or time.monotonic() < deadline:
            try:
                st = self.status(timeout_s=min(_STATUS_POLL_TIMEOUT_S, gone_s))
            except CallError as exc:
                silent = time.monotonic() - answered
                if silent > gone_s:
                    state = f"; it was {last.state}" if last is not None else ""
                    raise NoReply(
                        f"the orchestrator has not answered status for {silent:.3g} s while "
                        f"waiting for run {run_id}{state} ({exc}); is it running?"
                    ) from exc
                time.sleep(poll_s)
                continue
            answered = time.monotonic()
            if st.run_id == run_id:
                if on_status is not None and st != last:
                    on_status(st)
                last = st
                if run_ended(st):
                    return st
            time.sleep(poll_s)
        state = f"it was {last.state}" if last is not None else "no status of it came"
        raise RunTimeout(f"run {run_id} did not end within {timeout_s:.3g} s ({state})", last)

    def _control(self, action: Literal["pause", "resume", "abort"]) -> StatusReply:
        request = ControlRequest(action=action)
        return self._call(self.keys.orchestrator_control, request, StatusReply, None)

    def pause(self) -> StatusReply:
        """Pause the current run at its next safe point, the needle up (`RemoteError` if none)."""
        return self._control("pause")

    def resume(self) -> StatusReply:
        """Resume a paused run."""
        return self._control("resume")

    def abort(self) -> StatusReply:
        """Abort the current run: the colonies left are marked skipped, the state goes IDLE."""
        return self._control("abort")

    def destinations(
        self, action: Literal["list", "show", "retire"] = "list", name: str | None = None
    ) -> DestinationsReply:
        """The station's destinations and their used wells; `retire` starts a fresh plate."""
        request = DestinationsRequest(action=action, name=name)
        return self._call(self.keys.orchestrator_destinations, request, DestinationsReply, None)

    # devices ---------------------------------------------------------------------------------

    def stop(self, timeout_s: float | None = None) -> JointsReply:
        """Halt the arm at once (`arm/stop`): every servo holds where it is. Returns the joints."""
        return self._call(self.keys.arm_stop, StopRequest(), JointsReply, timeout_s)

    def capture(
        self,
        decode: bool = False,
        timeout_s: float | None = None,
        max_pixels: int = 4096 * 4096,
        **fields: Any,
    ) -> Frame:
        """Capture one frame from the camera.

        Args:
            decode: also decode it to an RGB array (needs OpenCV: the `camera` extra).
            timeout_s: reply timeout [s]; None uses the station's.
            max_pixels: with `decode`, a frame whose header states more pixels is refused
                (`ImageError`, a `ValueError`) before it is decoded.
            **fields: the `CaptureRequest` fields: `encoding` ("image/jpeg" | "image/png"),
                `jpeg_quality`.

        Example::

            with Station(connect="tcp/127.0.0.1:7447") as station:
                frame = station.capture()
                Path("plate.jpg").write_bytes(frame.data)
        """
        header, data = call_blob(
            self.session, self.keys.camera_capture, CaptureRequest(**fields), FrameHeader,
            timeout_s=timeout_s or self.timeout_s,
        )  # fmt: skip
        if data is None:
            raise CallError(f"{self.keys.camera_capture}: the reply carries no image bytes")
        frame = Frame(header=header, data=data)
        if decode:
            try:
                import cv2

                from colonypick.services.common.images import decode_checked
            except ImportError as exc:
                raise ImportError(
                    "capture(decode=True) needs OpenCV and Pillow: pip install 'colonypick[camera]'"
                ) from exc
            # measured from its header before decoding (ImageError, a ValueError, otherwise)
            bgr = decode_checked(data, max_pixels=max_pixels, flags=cv2.IMREAD_COLOR)
            frame.image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return frame

    def segment(
        self,
        image: bytes | str | Path | np.ndarray,
        timeout_s: float | None = None,
        **fields: Any,
    ) -> SegmentReply:
        """Segment an image with the vision service: the dish, every colony, its pick point.

        Args:
            image: the encoded image (bytes), a path to an image file, or an RGB / grey `uint8`
                array (sent as PNG; needs OpenCV).
            timeout_s: reply timeout [s]; None uses the station's.
            **fields: the `SegmentRequest` fields (`strategy`, `min_area_px`, `dish_mode`, ...).

        Example::

            with Station(connect="tcp/127.0.0.1:7447") as station:
                reply = station.segment("plate.jpg")
                print(reply.n_pickable, "of", len(reply.colonies), "colonies pickable")
        """
        blob = _image_bytes(image)
        request = SegmentRequest(**fields)
        reply, _mask = call_blob(
            self.session, self.keys.vision_segment, request, SegmentReply,
            timeout_s=timeout_s or self.timeout_s, blob=blob,
        )  # fmt: skip
        return reply

    def solve(
        self,
        points: Points,
        timeout_s: float | None = None,
        **fields: Any,
    ) -> SolveReply:
        """Solve inverse kinematics for tip targets in the `base` frame [m].

        Args:
            points: one target or many: a `Point3`, an (x, y, z) triple or a (3,) array, or a
                sequence of `Point3`s or triples, or an (N, 3) array [m].
            timeout_s: reply timeout [s]; None uses the station's.
            **fields: the other `SolveRequest` fields (`tolerance_m`, `approach`, `near`,
                `allow_partial`, `tip`).

        Raises:
            ValueError: `points` is not one or more finite (x, y, z) triples.

        Example::

            with Station(connect="tcp/127.0.0.1:7447") as station:
                reply = station.solve([(0.15, 0.0, 0.05)], allow_partial=True)
                print(reply.results[0].solution)
        """
        targets = _targets(points)
        request = SolveRequest(targets=targets, **fields)
        return self._call(self.keys.ik_solve, request, SolveReply, timeout_s)
