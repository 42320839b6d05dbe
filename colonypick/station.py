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
        final = station.run(plate="plate-1", max_colonies=3, wait=True)
        print(final.counts.picked, "picked")
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, overload

from pydantic import BaseModel

from colonypick.schemas.arm import JointsReply, StopRequest
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.common import Empty, Point3, ServiceInfo
from colonypick.schemas.ik import SolveReply, SolveRequest
from colonypick.schemas.keys import Keys, parse_alive
from colonypick.schemas.orchestrator import (
    ControlRequest,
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
    import numpy as np
    import zenoh

__all__ = [
    "BusError",
    "CallError",
    "CallTimeout",
    "Frame",
    "NoReply",
    "RemoteError",
    "RunTimeout",
    "Station",
    "StationError",
    "live_services",
    "run_ended",
]

StationError = CallError
"""Base of every failed call of a `Station` (the bus's `CallError`)."""

Rep = TypeVar("Rep", bound=BaseModel)

# A status query while the orchestrator restarts may hang until its timeout; short polls keep
# `wait` responsive to the end of the run.
_STATUS_POLL_TIMEOUT_S = 3.0


class RunTimeout(CallTimeout):
    """`wait` gave up before the run ended; `.last` is the newest status of the run, if any."""

    def __init__(self, message: str, last: StatusReply | None) -> None:
        super().__init__(message)
        self.last = last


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
            run_id = station.run(plate="plate-1", wait=False)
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

        `fields` are those of `RunRequest`: `plate`, `strategy`, `destination`, `max_colonies`.
        """
        request = RunRequest(**fields)
        return self._call(self.keys.orchestrator_run, request, RunReply, timeout_s)

    @overload
    def run(
        self,
        *,
        wait: Literal[False],
        timeout_s: float | None = None,
        on_status: Callable[[StatusReply], None] | None = None,
        **fields: Any,
    ) -> str: ...

    @overload
    def run(
        self,
        *,
        wait: Literal[True] = True,
        timeout_s: float | None = None,
        on_status: Callable[[StatusReply], None] | None = None,
        **fields: Any,
    ) -> StatusReply: ...

    def run(
        self,
        *,
        wait: bool = True,
        timeout_s: float | None = None,
        on_status: Callable[[StatusReply], None] | None = None,
        **fields: Any,
    ) -> str | StatusReply:
        """Start a picking run; with `wait` (the default), wait for its end.

        Args:
            wait: wait for the run to end and return its final `StatusReply`; False returns the
                run's id at once.
            timeout_s: with `wait`, give up after this long [s] (`RunTimeout`); None waits on.
            on_status: with `wait`, called with each new status of the run (a progress display).
            **fields: the `RunRequest` fields: `plate`, `strategy` ("inscribed" | "centroid"),
                `destination` ("dish" | "well_plate_96" | None), `max_colonies`.

        Example::

            with Station(connect="tcp/127.0.0.1:7447") as station:
                final = station.run(plate="plate-1", wait=True, on_status=print)
                assert final.state == "DONE"
        """
        reply = self.start_run(**fields)
        if not wait:
            return reply.run_id
        return self.wait(reply.run_id, timeout_s=timeout_s, on_status=on_status)

    def wait(
        self,
        run_id: str,
        timeout_s: float | None = None,
        on_status: Callable[[StatusReply], None] | None = None,
        poll_s: float = 0.25,
    ) -> StatusReply:
        """Poll the orchestrator's status until run `run_id` ends; return its final status.

        A run ends DONE, FAULT, or IDLE with a reason (aborted). No status for a while is expected
        while the orchestrator restarts (it resumes from its journal), so failed status calls are
        tolerated until `timeout_s` (None: no limit). `on_status` sees each changed status.

        Raises:
            RunTimeout: `timeout_s` passed first; `.last` holds the newest status of the run.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        last: StatusReply | None = None
        while deadline is None or time.monotonic() < deadline:
            try:
                st = self.status(timeout_s=_STATUS_POLL_TIMEOUT_S)
            except CallError:
                time.sleep(poll_s)
                continue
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
        """Pause the current run after the step in progress (`RemoteError` when none runs)."""
        return self._control("pause")

    def resume(self) -> StatusReply:
        """Resume a paused run."""
        return self._control("resume")

    def abort(self) -> StatusReply:
        """Abort the current run: the colonies left are marked skipped, the state goes IDLE."""
        return self._control("abort")

    # devices ---------------------------------------------------------------------------------

    def stop(self, timeout_s: float | None = None) -> JointsReply:
        """Halt the arm at once (`arm/stop`): every servo holds where it is. Returns the joints."""
        return self._call(self.keys.arm_stop, StopRequest(), JointsReply, timeout_s)

    def capture(
        self, decode: bool = False, timeout_s: float | None = None, **fields: Any
    ) -> Frame:
        """Capture one frame from the camera.

        Args:
            decode: also decode it to an RGB array (needs OpenCV: the `camera` extra).
            timeout_s: reply timeout [s]; None uses the station's.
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
                import numpy as np
            except ImportError as exc:
                raise ImportError(
                    "capture(decode=True) needs OpenCV: pip install 'colonypick[camera]'"
                ) from exc
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"the frame ({header.encoding}) does not decode")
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
        points: Sequence[Point3] | Sequence[Sequence[float]] | np.ndarray,
        timeout_s: float | None = None,
        **fields: Any,
    ) -> SolveReply:
        """Solve inverse kinematics for tip targets in the `base` frame [m].

        Args:
            points: `Point3`s or (x, y, z) triples [m], or an (N, 3) array.
            timeout_s: reply timeout [s]; None uses the station's.
            **fields: the other `SolveRequest` fields (`tolerance_m`, `approach`, `near`,
                `allow_partial`, `tip`).

        Example::

            with Station(connect="tcp/127.0.0.1:7447") as station:
                reply = station.solve([(0.15, 0.0, 0.05)], allow_partial=True)
                print(reply.results[0].solution)
        """
        targets = [
            p if isinstance(p, Point3) else Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
            for p in points
        ]
        request = SolveRequest(targets=targets, **fields)
        return self._call(self.keys.ik_solve, request, SolveReply, timeout_s)
