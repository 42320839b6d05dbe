"""The serial driver of the arm firmware, over ``serial.serial_for_url``.

One URL opens the real Uno (``/dev/ttyACM0``), the simavr pty, or ``loop://``. The driver syncs by
ping (the boot banner may have gone out before the port was opened), retransmits a frame with the
same sequence number when its reply does not come (the firmware answers a repeated seq again and
does not execute it twice), notices a firmware reset by its banner and then sends its limits and
speeds again, and reports a lost port as `LinkDown`. A command in flight when the firmware resets
or the port disappears is never sent again: nobody can prove it was not executed.

The firmware stops a motion that hears no valid frame for its host-silence timeout (``W``, sent
at every connection): while a motion runs, the driver's keep-alive thread sends a frame (a ping
while the status streams, else a status request) whenever nothing was written for `keepalive_s`,
so only a host that is really gone (crashed, hung, cable pulled) trips it. The keep-alive of a
motion ends at the firmware's planned time of the move plus `keepalive_margin_s` (or the time
its caller said it would watch), so a caller that went away does not keep an arm moving on its
behalf. When the watchdog trips, the wait for the move (or the next move) raises `HostSilence`,
with the reason; the driver clears that flag (``F``) itself only when no other fault is latched
(``F`` clears them all: a watchdog reset or a brown-out is not the driver's to forget).

`boot_id` and `booted_s` name the firmware's run as this driver knows it: new at every
connection (opening a real Uno's port reboots it: the DTR pulse of its USB chip) and at every
reset banner. A boot drives every servo home: what the syringe held before is not known.

Positions here are servo angles in centidegrees; the joint map turns URDF units into them.
"""

from __future__ import annotations

import contextlib
import logging
import random
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import serial

from colonypick.services.arm import protocol
from colonypick.services.arm.protocol import Banner, ChannelConfig, Frame, Status

log = logging.getLogger(__name__)


class LinkError(RuntimeError):
    """The base of every driver failure."""


class LinkDown(LinkError):
    """The port is closed, gone, or was never synchronised."""


class LinkTimeout(LinkError):
    """No reply after every retransmission."""


class FirmwareReset(LinkError):
    """The firmware rebooted while a command was in flight; its effect is unknown."""


class HostSilence(LinkError):
    """The firmware's host-silence watchdog stopped the arm: no frame came within its timeout.

    ``status`` is the firmware's status at the stop (``None`` when the refusal of a move told).
    """

    def __init__(self, message: str, status: Status | None = None) -> None:
        super().__init__(message)
        self.status = status


class Nack(LinkError):
    """The firmware refused a command; ``code`` is its nack code (see `protocol.NACK_CODES`)."""

    def __init__(self, code: str, command: str) -> None:
        super().__init__(f"firmware refused {command!r}: {code} ({protocol.NACK_CODES.get(code)})")
        self.code = code
        self.command = command


UNSAFE_TO_REPEAT = frozenset({"M", "X"})
"""Commands a reset in flight may have executed: never sent again (the rest are idempotent)."""


class ArmDriver:
    """A synchronised link to the arm firmware.

    ``limits`` (channel -> (lo, hi) cdeg) and ``speeds`` (channel -> (vmax cdeg/s, amax
    cdeg/s^2)) are sent at every (re)connection and after every firmware reset. ``stream_hz``
    asks the firmware to push status reports at that rate (0: poll with `status`).
    """

    def __init__(
        self,
        url: str,
        baudrate: int = 115200,
        reply_timeout_s: float = 0.2,
        retries: int = 3,
        stream_hz: int = 25,
        limits: dict[int, tuple[int, int]] | None = None,
        speeds: dict[int, tuple[int, int]] | None = None,
        silence_timeout_ms: int = 1000,
        keepalive_s: float | None = None,
        keepalive_margin_s: float = 2.0,
    ) -> None:
        if not (100 <= silence_timeout_ms <= 60000):
            raise ValueError(f"silence_timeout_ms = {silence_timeout_ms}: 100..60000 ms")
        if not (0.0 <= keepalive_margin_s <= 600.0):
            raise ValueError(f"keepalive_margin_s = {keepalive_margin_s}: 0..600 s")
        self.keepalive_margin_s = keepalive_margin_s
        """How long past a move's planned time the keep-alive goes on [s]."""
        self.silence_timeout_ms = silence_timeout_ms
        """The firmware's host-silence timeout, sent at every connection (``W``)."""
        self.keepalive_s = silence_timeout_ms / 4000 if keepalive_s is None else keepalive_s
        """Longest quiet spell on the port while a motion runs [s]: well under the timeout."""
        self.silence_timeout_applied_ms: int | None = None
        """What the firmware took (None: a firmware without the host-silence watchdog)."""
        self.keepalive_polls = 0
        self.boot_id: str | None = None
        """The firmware's run as this driver knows it: new at each connection and reset."""
        self.booted_s: float | None = None
        """Unix time at which `boot_id` began (the connection or the reset banner) [s]."""
        self.url = url
        self.baudrate = baudrate
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.stream_hz = stream_hz
        self.limits: dict[int, tuple[int, int]] = dict(limits or {})
        self.speeds: dict[int, tuple[int, int]] = dict(speeds or {})
        self.banner: Banner | None = None
        self.firmware: str | None = None
        self.channels: list[ChannelConfig] = []
        self.resets = 0
        self.retransmissions = 0
        self.frames_sent = 0
        """Writes to the port (commands, retransmissions, raw bytes): what reached the cable."""
        self.on_status: list[Callable[[Status], None]] = []
        self.on_reset: list[Callable[[Banner], None]] = []
        self.on_disconnect: list[Callable[[str], None]] = []

        self._ser: Any = None
        self._reader: threading.Thread | None = None
        self._running = False
        self._synced = False
        self._ready = False
        self._req_lock = threading.RLock()
        self._cond = threading.Condition()
        self._pending_seq: int | None = None
        self._pending_cmd = ""
        self._pending_reply: Frame | None = None
        self._pending_error: LinkError | None = None
        self._pending_nack0 = False
        self._frame_nacks: deque[Frame] = deque(maxlen=32)
        self._status: Status | None = None
        self._status_time = 0.0
        self._status_count = 0
        self._reply_status_index = 0
        self._seq = random.randint(1, 0xFFFE)
        self._down_reason: str | None = "not connected"
        self._motion_active = False  # an M was acked and no status since says every channel idle
        self._last_write = 0.0
        self._keepalive_until = 0.0  # monotonic time the keep-alive of the motion ends
        self._keepalive: threading.Thread | None = None
        self._generation = 0

    # ---- connection ----
    @property
    def connected(self) -> bool:
        """The port is open, the firmware answered and has its settings and a fresh status."""
        return self._ready and self._linked()

    def _linked(self) -> bool:
        return self._ser is not None and self._synced and self._down_reason is None

    def connect(self, timeout_s: float = 5.0) -> None:
        """Open the port, sync by ping, read the firmware's description, send the settings.

        Raises `LinkDown` when the port cannot be opened or nothing answers within ``timeout_s``.
        """
        self.close()
        try:
            # exclusive: a second process on the same port (a selftest while the service runs)
            # gets a clear error instead of interleaving frames with the service's
            ser = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=0.02, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkDown(f"cannot open {self.url}: {exc}") from exc
        ser.reset_input_buffer()
        with self._cond:
            self._status = None  # the last report was another firmware's, maybe
            self._status_time = 0.0
        self._ser = ser
        self._down_reason = None
        self._synced = False
        self._running = True
        self._reader = threading.Thread(target=self._read_loop, name="arm-serial", daemon=True)
        self._reader.start()
        self._generation += 1
        self._keepalive = threading.Thread(
            target=self._keepalive_loop, args=(self._generation,), name="arm-keepalive",
            daemon=True,
        )
        self._keepalive.start()
        deadline = time.monotonic() + timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                self._request("P", (), timeout_s=0.25, retries=0)
                break
            except LinkTimeout as exc:
                last = exc
            except LinkDown:
                raise
            except (Nack, FirmwareReset) as exc:
                last = exc  # a banner or noise while syncing: ping again
        else:
            self.close()
            raise LinkDown(f"no answer from the firmware on {self.url}: {last}")
        self._synced = True
        info = self.request("I")
        self.firmware = " ".join(info.args[1:3]) if len(info.args) >= 3 else None
        nch = int(info.args[3]) if len(info.args) >= 4 else protocol.NCH
        self.channels = [protocol.parse_channel(self.request("C", ch)) for ch in range(nch)]
        self.apply_settings()
        self.status()
        self._new_boot()
        self._ready = True
        log.info(
            "arm firmware %s on %s, %d channels (boot %s)", self.firmware, self.url, nch,
            self.boot_id,
        )  # fmt: skip

    def _new_boot(self) -> None:
        with self._cond:
            self.boot_id = secrets.token_hex(4)
            self.booted_s = time.time()

    def apply_settings(self) -> None:
        """Send limits, speeds and the status stream rate (done at connect and after a reset)."""
        for ch, (lo, hi) in sorted(self.limits.items()):
            self.request("L", ch, lo, hi)
        for ch, (v, a) in sorted(self.speeds.items()):
            self.request("V", ch, v, a)
        self.request("R", self.stream_hz)
        try:
            reply = self.request("W", self.silence_timeout_ms)
            self.silence_timeout_applied_ms = int(reply.args[1])
        except Nack as exc:
            if exc.code != "cmd":
                raise
            self.silence_timeout_applied_ms = None  # an older firmware: no such watchdog
        self.channels = [
            protocol.parse_channel(self.request("C", ch)) for ch in range(len(self.channels))
        ]

    def close(self) -> None:
        """Close the port and stop the reader (safe to call twice)."""
        self._running = False
        self._ready = False
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):  # a vanished port may raise anything
                ser.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._reader = None
        if self._keepalive is not None and self._keepalive is not threading.current_thread():
            self._keepalive.join(timeout=1.0)
        self._keepalive = None
        self._motion_active = False
        self._synced = False
        if self._down_reason is None:
            self._down_reason = "closed"
        self._fail_pending(LinkDown("link closed"))

    def __enter__(self) -> ArmDriver:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- reader ----
    def _read_loop(self) -> None:
        reader = protocol.LineReader()
        ser = self._ser
        while self._running and ser is not None:
            try:
                chunk = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if self._running:
                    self._link_lost(f"port lost: {exc}")
                return
            if not chunk:
                continue
            for line in reader.feed(chunk):  # bounded: a line without an end is cut as noise
                try:
                    self._handle_line(line)
                except Exception:  # a bad line or a callback must not end the reader
                    log.exception("error handling %r", line)

    def _keepalive_loop(self, generation: int) -> None:
        """While a motion runs, never let the port stay quiet for `keepalive_s`."""
        period = max(0.01, min(0.05, self.keepalive_s / 4))
        while self._running and self._generation == generation:
            time.sleep(period)
            if not (self._motion_active and self._linked()):
                continue
            if time.monotonic() > self._keepalive_until:
                continue  # past the plan and its margin: the caller is gone, or the move stuck
            if time.monotonic() - self._last_write < self.keepalive_s:
                continue
            if not self._req_lock.acquire(blocking=False):
                continue  # a request is under way: its frames keep the link alive
            try:
                self.keepalive_polls += 1
                # a ping while the status streams (a polled status would interleave with the
                # stream's); without a stream, a status also tells when the motion is over
                # one try, no retransmission: a lost ping must not hold the lock an arm/stop
                # needs (the next keep-alive comes a quarter of the timeout later anyway)
                self._request("P" if self.stream_hz else "S", (), self.reply_timeout_s, 0)
            except (LinkError, protocol.ProtocolError) as exc:
                log.debug("keep-alive status failed: %s", exc)
            finally:
                self._req_lock.release()

    def _link_lost(self, reason: str) -> None:
        first = self._down_reason is None
        self._down_reason = reason
        self._synced = False
        self._ready = False
        if first:
            # let go of the device at once, before a waiter hears of it: a USB port that
            # re-enumerates while its old file is still open comes back under another name
            # (/dev/ttyACM1)
            ser = self._ser
            if ser is not None:
                with contextlib.suppress(Exception):
                    ser.close()
        if first:
            log.warning("arm link down: %s", reason)
            # before a waiter hears of it: whoever the waiter tells finds the reason recorded
            for cb in list(self.on_disconnect):
                try:
                    cb(reason)
                except Exception:
                    log.exception("on_disconnect callback failed")
        self._fail_pending(LinkDown(reason))

    def _fail_pending(self, err: LinkError) -> None:
        with self._cond:
            if self._pending_seq is not None:
                self._pending_error = err
            self._cond.notify_all()

    def _handle_line(self, line: bytes) -> None:
        try:
            frame = protocol.decode(line)
        except protocol.ProtocolError as exc:
            log.debug("ignored line: %s", exc)
            return
        if frame.kind not in ("A", "N", "S", "B"):
            log.debug("not a firmware frame (an echo?): %s", frame)
            return
        if frame.kind == "S" and frame.seq == 0:
            self._set_status(frame)
            return
        if frame.kind == "B":
            self._on_banner(frame)
            return
        with self._cond:
            if frame.seq == 0 and frame.kind == "N":
                self._frame_nacks.append(frame)
                if self._pending_seq is not None:
                    self._pending_nack0 = True  # our frame arrived garbled: send it again
                self._cond.notify_all()
                return
            if self._pending_seq is not None and frame.seq == self._pending_seq:
                if frame.kind == "S":
                    self._set_status(frame)
                if frame.kind == "A" and self._pending_cmd == "M":
                    self._motion_active = True  # keep the link alive until a status says idle
                    planned_s = int(frame.args[1]) / 1000 if len(frame.args) > 1 else 0.0
                    self._keepalive_until = (
                        time.monotonic() + planned_s + self.keepalive_margin_s
                    )
                self._pending_reply = frame
                self._reply_status_index = self._status_count
                self._cond.notify_all()
            else:
                log.debug("stale reply %s", frame)

    def _set_status(self, frame: Frame) -> None:
        try:
            st = protocol.parse_status(frame)
        except protocol.ProtocolError as exc:
            log.debug("%s", exc)
            return
        with self._cond:
            if not st.moving:
                self._motion_active = False
            self._status = st
            self._status_time = time.monotonic()
            self._status_count += 1
            self._cond.notify_all()
        for cb in list(self.on_status):
            try:
                cb(st)
            except Exception:
                log.exception("on_status callback failed")

    def _on_banner(self, frame: Frame) -> None:
        try:
            self.banner = protocol.parse_banner(frame)
        except protocol.ProtocolError:
            return
        if not self._synced:
            log.info("firmware boot banner while syncing (cause 0x%02X)", self.banner.reset_cause)
            return  # connect() sends every setting anyway
        self.resets += 1
        self._new_boot()
        log.warning(
            "arm firmware reset (cause 0x%02X), boot %s", self.banner.reset_cause, self.boot_id
        )
        with self._cond:
            if self._pending_seq is not None and self._pending_cmd not in UNSAFE_TO_REPEAT:
                self._pending_nack0 = True  # idempotent: simply send it again
                self._cond.notify_all()
            else:
                self._fail_pending(
                    FirmwareReset("the firmware rebooted while a command was in flight")
                )
        if self._synced:
            banner = self.banner
            threading.Thread(target=self._after_reset, args=(banner,), daemon=True).start()

    def _after_reset(self, banner: Banner) -> None:
        try:
            self.apply_settings()
        except (LinkError, protocol.ProtocolError) as exc:
            # the firmware runs on its compiled limits only: not ready until a reconnect has
            # sent the host's again
            self._link_lost(f"settings not restored after a firmware reset: {exc}")
        for cb in list(self.on_reset):
            try:
                cb(banner)
            except Exception:
                log.exception("on_reset callback failed")

    # ---- requests ----
    def _next_seq(self) -> int:
        self._seq = self._seq % 0xFFFF + 1
        return self._seq

    def request(
        self, cmd: str, *args: int | str, timeout_s: float | None = None, retries: int | None = None
    ) -> Frame:
        """Send one command and return its reply frame (A or S); raise `Nack` on a refusal.

        A missing reply is retransmitted with the same seq up to ``retries`` times.
        """
        if not self._linked():
            raise LinkDown(self._down_reason or "not synchronised")
        return self._request(cmd, args, timeout_s, retries)

    def _request(
        self,
        cmd: str,
        args: tuple[int | str, ...],
        timeout_s: float | None,
        retries: int | None,
    ) -> Frame:
        timeout = self.reply_timeout_s if timeout_s is None else timeout_s
        tries = 1 + (self.retries if retries is None else retries)
        with self._req_lock:
            seq = self._next_seq()
            data = protocol.encode(seq, cmd, *args)
            with self._cond:
                self._pending_seq = seq
                self._pending_cmd = cmd
                self._pending_reply = None
                self._pending_error = None
            try:
                for attempt in range(tries):
                    if attempt:
                        self.retransmissions += 1
                        log.info("retransmitting seq %d (%s), try %d", seq, cmd, attempt + 1)
                    with self._cond:
                        self._pending_nack0 = False
                    self._write(data)
                    deadline = time.monotonic() + timeout
                    with self._cond:
                        while True:
                            if self._pending_error is not None:
                                raise self._pending_error
                            if self._pending_reply is not None:
                                reply = self._pending_reply
                                break
                            if self._pending_nack0:
                                reply = None
                                break
                            left = deadline - time.monotonic()
                            if left <= 0:
                                reply = None
                                break
                            self._cond.wait(left)
                    if reply is None:
                        continue
                    if reply.kind == "N":
                        raise Nack(reply.args[0] if reply.args else "?", cmd)
                    return reply
                raise LinkTimeout(f"no reply to {cmd!r} (seq {seq}) after {tries} tries")
            finally:
                with self._cond:
                    self._pending_seq = None

    def _write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise LinkDown(self._down_reason or "not connected")
        try:
            ser.write(data)
            self._last_write = time.monotonic()
            self.frames_sent += 1
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: the port was closed under the write (link lost)
            # the same loss as the reader's: whichever of the two meets it first names it
            self._link_lost(f"port lost: write failed: {exc}")
            raise LinkDown(f"port lost: write failed: {exc}") from exc

    def send_raw(self, data: bytes, wait_s: float = 0.3) -> list[Frame]:
        """Write raw bytes (garbage, a corrupt frame) and return the frame-level nacks they drew."""
        with self._req_lock:
            with self._cond:
                self._frame_nacks.clear()
            self._write(data)
            time.sleep(wait_s)
            with self._cond:
                return list(self._frame_nacks)

    # ---- commands ----
    def ping(self) -> float:
        """One ping; returns the round trip [s]."""
        t = time.perf_counter()
        self.request("P")
        return time.perf_counter() - t

    def move(
        self, targets_cdeg: dict[int, int], duration_ms: int = 0, watch_s: float | None = None
    ) -> int:
        """Start a move of some channels; returns the firmware's planned time [ms].

        The firmware stretches ``duration_ms`` to its own speed limits; 0 = as fast as allowed.
        A target outside the firmware's limits raises `Nack` with code ``limit`` and nothing moves.
        The keep-alive holds the link for the planned time plus `keepalive_margin_s`, or for
        ``watch_s`` when given (how long the caller will watch this motion [s]).
        """
        args: list[int] = [max(0, int(duration_ms))]
        for ch, pos in sorted(targets_cdeg.items()):
            args += [int(ch), int(pos)]
        try:
            reply = self.request("M", *args)
        except Nack as exc:
            if exc.code == "silent":
                self._host_silence(None)
            raise
        if watch_s is not None:
            self._keepalive_until = time.monotonic() + max(0.0, watch_s)
        return int(reply.args[1])

    def _host_silence(self, st: Status | None) -> None:
        """Acknowledge a stop by the host-silence watchdog and raise `HostSilence`.

        The flag is cleared (``F``, so the next move may run) only when it is the only latched
        fault: ``F`` clears every flag, and a watchdog reset, a UART overrun or a brown-out
        latched beside it is for a person to read. Then it stays, and every move is refused
        (`HostSilence` again) until `clear_faults` (the arm service's home does it).
        """
        # the flags of now, not of the status that reported the stop: a fault latched since
        # would be wiped unseen by the F below
        flags = None
        with contextlib.suppress(LinkError, protocol.ProtocolError):
            flags = self.status()
        if flags is None:
            flags = st
        others = [n for n in (flags.fault_names() if flags else []) if n != "host_silent"]
        if flags is not None and not others:
            with contextlib.suppress(LinkError):
                self.request("F")  # told once: the next move may run
        kept = ""
        if others:
            kept = (
                f"; also latched: {', '.join(others)}, so the flags are not cleared "
                "automatically: moves stay refused until the faults are cleared"
            )
        elif flags is None:
            kept = "; its flags could not be read, so they were not cleared"
        where = ""
        if st is not None:
            where = (
                f"; it holds at {list(st.current_cdeg)} cdeg, short of its targets "
                f"{list(st.target_cdeg)}"
            )
        raise HostSilence(
            "the firmware's host-silence watchdog stopped the arm: no frame from the host within "
            f"{self.silence_timeout_applied_ms or self.silence_timeout_ms} ms while it moved"
            + where
            + kept,
            st,
        )

    def stop(self) -> Status:
        """Hold every channel where it is, at once; returns the status after the stop."""
        self.request("H")
        return self.status()

    def status(self) -> Status:
        """Ask for a status report."""
        return protocol.parse_status(self.request("S"))

    def clear_faults(self) -> None:
        """Clear the firmware's latched fault flags."""
        self.request("F")

    def reboot(self) -> None:
        """Reboot the firmware through its watchdog (its banner follows)."""
        self.request("X")

    @property
    def last_status(self) -> Status | None:
        """The newest status report (streamed or asked for)."""
        return self._status

    @property
    def last_status_age_s(self) -> float:
        """Seconds since the newest status report (inf before the first)."""
        return time.monotonic() - self._status_time if self._status is not None else float("inf")

    def status_index(self) -> int:
        """A counter of status reports received, for `wait_idle`."""
        return self._status_count

    @property
    def reply_status_index(self) -> int:
        """`status_index` at the moment the last reply arrived."""
        return self._reply_status_index

    def wait_idle(self, after_index: int, timeout_s: float) -> Status:
        """Wait for a status report newer than ``after_index`` with no channel moving.

        Polls with ``S`` when no report streams in. Raises `LinkTimeout` after ``timeout_s``,
        `LinkDown` if the link drops, `HostSilence` if the firmware stopped the motion because
        the host went quiet (the flag is then acknowledged, so the next move may run).
        """
        deadline = time.monotonic() + timeout_s
        poll_after = max(0.1, 3.0 / self.stream_hz) if self.stream_hz else 0.05
        while True:
            with self._cond:
                while True:
                    if self._down_reason is not None:
                        raise LinkDown(self._down_reason)
                    st = self._status
                    if st is not None and self._status_count > after_index and not st.moving:
                        if st.host_silent:
                            break
                        return st
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise LinkTimeout("motion did not finish in time")
                    if time.monotonic() - self._status_time > poll_after:
                        break
                    self._cond.wait(min(left, poll_after))
            if st is not None and self._status_count > after_index and not st.moving:
                self._host_silence(st)  # raises (outside the condition: it sends F)
            self.status()
