"""`colonypick teach`: jog the arm from the keyboard and write what it touched to the station file.

A lab sets a station up by pointing, not by typing metres: the tip is jogged over the plate's
centre, down onto the agar, onto a destination plate's well A1 and its well H12, and each is
recorded; `w` writes them into the station file (comments and everything else kept, with
ruamel.yaml's round trip):

- `orchestrator.plate_center_m`: the tip's (x, y) where `p` was pressed;
- `orchestrator.agar_z_m`: the tip's z where `g` was pressed (the tip touching the agar);
- `orchestrator.destinations.<NAME>`: a 96-well plate from A1 (`a`) and H12 (`h`): `origin_m` is
  A1, `yaw_rad` the turn that puts H12 where it was found, `z_m` the mean height of the two.
  A1 to H12 must be 117 mm apart (7 x 11 wells at 9 mm) within 3 mm, else the wells are wrong.

Every jog is a tip target in the `base` frame, solved by `ik/solve` with the syringe pointing
down and checked by the arm service against its limits like any motion; a target IK cannot
reach, below the bench (z < 0), or whose solution turns any joint by more than `MAX_JOG_RAD`
(another arm configuration: the needle would sweep) leaves the arm where it is, with the reason.
Jogs start after `o` has put the tip above the station file's plate centre (so the first motion
is a known one, not a jump from wherever the arm was). A jog is at most 10 mm and waits for its
move; keys pressed meanwhile are dropped, so a held key never queues motions. Space, between
jogs, stops the arm (`arm/stop`).

Keys: arrows move x/y (up: away from the base, +x; left: +y), Page Up / Page Down move z,
`[` / `]` make the step smaller / larger (0.1 to 10 mm), `o` go to the start point, `p` `g` `a`
`h` record, `w` write, `q` quit. `Teacher` is the same without a terminal (the Python API).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from colonypick.services.common.exitcodes import ExitCode

STEPS_MM = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
PITCH_M = 0.009
A1_TO_H12_M = math.hypot(7 * PITCH_M, 11 * PITCH_M)
A1_TO_H12_SLACK_M = 0.003
START_ABOVE_M = 0.03  # the start point: this far above the agar, over the plate centre
MAX_JOG_RAD = 0.35  # a jog's solution may turn a joint by at most this (20 deg) [rad]


class TeachError(RuntimeError):
    """A jog or a record that cannot be done; the arm is where it was."""


@dataclass
class Taught:
    """What was recorded: tip points (x, y, z) in `base` [m] by what they mark."""

    points: dict[str, tuple[float, float, float]] = field(default_factory=dict)

    def updates(self, destination: str) -> dict[str, Any]:
        """The `orchestrator` fields to write, from the points recorded so far.

        Raises:
            TeachError: A1 and H12 are not 117 mm apart (within 3 mm).
        """
        out: dict[str, Any] = {}
        if "plate" in self.points:
            x, y, _ = self.points["plate"]
            out["plate_center_m"] = [round(x, 5), round(y, 5)]
        if "agar" in self.points:
            out["agar_z_m"] = round(self.points["agar"][2], 5)
        if "a1" in self.points and "h12" in self.points:
            (x1, y1, z1), (x2, y2, z2) = self.points["a1"], self.points["h12"]
            dist = math.hypot(x2 - x1, y2 - y1)
            if abs(dist - A1_TO_H12_M) > A1_TO_H12_SLACK_M:
                raise TeachError(
                    f"A1 and H12 are {dist * 1000:.1f} mm apart; a 96-well plate's are "
                    f"{A1_TO_H12_M * 1000:.1f} mm: record them again"
                )
            # H12 sits at (-7 p, -11 p) from A1 in the plate's own axes (rows along -x, columns
            # along -y, DestinationConfig); the yaw turns that onto what was measured.
            yaw = math.atan2(y2 - y1, x2 - x1) - math.atan2(-11 * PITCH_M, -7 * PITCH_M)
            yaw = math.atan2(math.sin(yaw), math.cos(yaw))
            out["destinations"] = {
                destination: {
                    "kind": "plate96",
                    "origin_m": [round(x1, 5), round(y1, 5)],
                    "yaw_rad": round(yaw, 5),
                    "z_m": round((z1 + z2) / 2, 5),
                }
            }
        return out


def write_station_file(path: Path, orchestrator: dict[str, Any]) -> None:
    """Merge `orchestrator` fields into the station file's section, keeping its comments.

    Written to a temporary file beside it, then renamed over it: a crash leaves the old file.
    """
    from ruamel.yaml import YAML
    from ruamel.yaml.comments import CommentedMap, CommentedSeq

    yaml = YAML()  # round trip: comments, order and style survive
    data = yaml.load(path.read_text()) if path.exists() else None
    if data is None:
        data = CommentedMap()
    section = data.get("orchestrator")
    if section is None:
        section = data["orchestrator"] = CommentedMap()

    def flow(v: list[float]) -> CommentedSeq:
        seq = CommentedSeq(v)
        seq.fa.set_flow_style()
        return seq

    for key, value in orchestrator.items():
        if key == "destinations":
            dests = section.get("destinations")
            if dests is None:
                dests = section["destinations"] = CommentedMap()
            for name, fields in value.items():
                dest = dests.get(name)
                if dest is None:
                    dest = dests[name] = CommentedMap()
                for k, v in fields.items():
                    dest[k] = flow(v) if isinstance(v, list) else v
                for k in ("slots", "pitch_m", "rows", "cols"):  # the taught grid replaces them
                    if k in dest:
                        del dest[k]
        else:
            section[key] = flow(value) if isinstance(value, list) else value
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        yaml.dump(data, f)
    os.replace(tmp, path)


class Teacher:
    """Jog the tip and record points, through a live station (no terminal: the Python API).

    Args:
        station: an open `colonypick.Station`.
        cfg: the station's orchestrator config (plate centre, agar height, links, tolerances).
        destination: the destination plate `a` / `h` teach.
    """

    def __init__(self, station: Any, cfg: Any, destination: str = "plate-1") -> None:
        from colonypick.schemas.arm import ArmState
        from colonypick.services.common.bus import decode_sample

        self.station, self.cfg, self.destination = station, cfg, destination
        self.step_mm = 1.0
        self.tip: tuple[float, float, float] | None = None
        self.started = False
        self.taught = Taught()
        self._state: Any = None
        self._cond = threading.Condition()

        def on_state(sample: Any) -> None:
            st = decode_sample(sample, ArmState)[0]
            with self._cond:
                self._state = st
                self._cond.notify_all()

        self._sub = station.session.declare_subscriber(station.keys.arm_state, on_state)

    def close(self) -> None:
        """Stop listening to the arm."""
        self._sub.undeclare()

    def joints(self, timeout_s: float = 5.0) -> dict[str, float]:
        """The arm's joints from its latest `arm/state` (waits for one)."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._state is not None, timeout_s):
                raise TeachError("no arm/state from the arm: is the arm service up?")
            return dict(self._state.joints)

    def _move_to(self, target: tuple[float, float, float]) -> tuple[float, float, float]:
        from colonypick.schemas.arm import MoveReply, MoveRequest
        from colonypick.schemas.ik import Approach, FKReply, FKRequest
        from colonypick.services.common.bus import RemoteError, call
        from colonypick.services.orchestrator.client import arm_joints

        if target[2] < 0.0:
            raise TeachError(f"z {target[2] * 1000:.1f} mm is below the bench")
        rep = self.station.solve(
            [target],
            tip=self.cfg.tip_link,
            tolerance_m=self.cfg.ik_tolerance_m,
            approach=Approach(axis_down=True, tolerance_rad=self.cfg.axis_tolerance_rad),
            near=arm_joints(self.joints()) or None,
            allow_partial=True,
        )
        res = rep.results[0]
        if res.solution is None:
            why = res.error.message if res.error else "no solution"
            raise TeachError(f"cannot reach {_mm(target)}: {why}")
        now = arm_joints(self.joints())
        if self.started:  # a jog, not the start move: no jump to another configuration
            turn = {k: abs(v - now[k]) for k, v in arm_joints(res.solution.joints).items()
                    if k in now}  # fmt: skip
            worst = max(turn, key=lambda k: turn[k]) if turn else None
            if worst is not None and turn[worst] > MAX_JOG_RAD:
                raise TeachError(
                    f"{_mm(target)} needs {worst} turned by {turn[worst]:.2f} rad: another arm "
                    "configuration; jog in smaller steps or press o"
                )
        try:
            moved = call(
                self.station.session, self.station.keys.arm_move,
                MoveRequest(joints=arm_joints(res.solution.joints), wait=True), MoveReply,
                timeout_s=40.0,
            )  # fmt: skip
        except RemoteError as exc:
            raise TeachError(f"the arm refused: {exc.error.code}: {exc.error.message}") from exc
        # where the tip is: FK of the joints the firmware reports reached, not of the target
        fk = call(
            self.station.session, self.station.keys.ik_fk,
            FKRequest(joints=moved.reached or moved.commanded, links=[self.cfg.tip_link]),
            FKReply, timeout_s=5.0,
        )  # fmt: skip
        x, y, z = fk.poses[self.cfg.tip_link].position
        self.tip = (float(x), float(y), float(z))
        return self.tip

    def go_start(self) -> tuple[float, float, float]:
        """Put the tip above the station file's plate centre; jogs are allowed from then on."""
        x, y = self.cfg.plate_center_m
        tip = self._move_to((x, y, self.cfg.agar_z_m + START_ABOVE_M))
        self.started = True
        return tip

    def jog(self, dx_mm: float, dy_mm: float, dz_mm: float) -> tuple[float, float, float]:
        """Move the tip by (dx, dy, dz) [mm] in `base`; the new tip point [m]."""
        if not self.started or self.tip is None:
            raise TeachError("press o first: the tip goes above the plate centre, then jogs")
        x, y, z = self.tip
        return self._move_to((x + dx_mm / 1000, y + dy_mm / 1000, z + dz_mm / 1000))

    def finer(self) -> float:
        """The next smaller step [mm]."""
        k = STEPS_MM.index(self.step_mm) if self.step_mm in STEPS_MM else 3
        self.step_mm = STEPS_MM[max(0, k - 1)]
        return self.step_mm

    def coarser(self) -> float:
        """The next larger step [mm]."""
        k = STEPS_MM.index(self.step_mm) if self.step_mm in STEPS_MM else 3
        self.step_mm = STEPS_MM[min(len(STEPS_MM) - 1, k + 1)]
        return self.step_mm

    def record(self, what: str) -> tuple[float, float, float]:
        """Record the tip's point as `plate`, `agar`, `a1` or `h12`."""
        if self.tip is None:
            raise TeachError("nothing to record yet: press o, then jog")
        dest = self.cfg.destinations.get(self.destination)
        if what in ("a1", "h12") and dest is not None and (
            dest.kind != "plate96" or dest.slots is not None
        ):
            raise TeachError(
                f"{self.destination} is a {dest.kind}{' of explicit slots' if dest.slots else ''}"
                " in the station file: a and h teach a 96-well plate's grid"
            )
        self.taught.points[what] = self.tip
        return self.tip

    def stop(self) -> None:
        """Halt the arm at once (`arm/stop`)."""
        self.station.stop()


def _mm(p: tuple[float, float, float]) -> str:
    return "(" + ", ".join(f"{v * 1000:.1f}" for v in p) + ") mm"


LABELS = {"plate": "plate centre", "agar": "agar height", "a1": "A1", "h12": "H12"}
RECORD_KEYS = {"p": "plate", "g": "agar", "a": "a1", "h": "h12"}
HELP = (
    "arrows: x/y   PgUp/PgDn: z   [ ]: step   o: go to start   p: plate centre   g: agar   "
    "a: A1   h: H12   w: write   space: STOP   q: quit"
)


def _loop(scr: Any, teacher: Teacher, path: Path) -> int:
    import curses

    curses.curs_set(0)
    message = "press o: the tip goes above the plate centre of the station file"
    moves = {
        curses.KEY_UP: (1, 0, 0), curses.KEY_DOWN: (-1, 0, 0),
        curses.KEY_LEFT: (0, 1, 0), curses.KEY_RIGHT: (0, -1, 0),
        curses.KEY_PPAGE: (0, 0, 1), curses.KEY_NPAGE: (0, 0, -1),
    }  # fmt: skip
    written = True
    while True:
        scr.erase()
        scr.addstr(0, 0, f"colonypick teach: {path}  (destination {teacher.destination})")
        scr.addstr(1, 0, HELP[: max(10, curses.COLS - 1)])
        tip = _mm(teacher.tip) if teacher.tip else "unknown (press o)"
        scr.addstr(3, 0, f"tip {tip}   step {teacher.step_mm:g} mm")
        for k, (name, label) in enumerate(LABELS.items()):
            p = teacher.taught.points.get(name)
            scr.addstr(5 + k, 2, f"{label:<13} {_mm(p) if p else '-'}")
        scr.addstr(10, 0, message[: max(10, curses.COLS - 1)])
        scr.refresh()
        curses.flushinp()  # keys pressed during the last move are dropped, never queued
        key = scr.getch()
        try:
            if key in moves:
                dx, dy, dz = (teacher.step_mm * v for v in moves[key])
                message = f"tip at {_mm(teacher.jog(dx, dy, dz))}"
            elif key == ord("["):
                message = f"step {teacher.finer():g} mm"
            elif key == ord("]"):
                message = f"step {teacher.coarser():g} mm"
            elif key == ord("o"):
                message = f"at the start point {_mm(teacher.go_start())}: jog"
            elif key in (ord(c) for c in RECORD_KEYS):
                what = RECORD_KEYS[chr(key)]
                message = f"recorded {LABELS[what]} at {_mm(teacher.record(what))}"
                written = False
            elif key == ord("w"):
                updates = teacher.taught.updates(teacher.destination)
                if not updates:
                    message = "nothing recorded yet"
                else:
                    write_station_file(path, updates)
                    written = True
                    message = f"written to {path}: {', '.join(sorted(updates))}"
            elif key == ord(" "):
                teacher.stop()
                message = "stopped (arm/stop): the arm holds; jog or o to go on"
            elif key == ord("q"):
                if written:
                    return ExitCode.OK
                message = "recorded points not written: w writes them, q again quits"
                written = True
        except TeachError as exc:
            message = f"! {exc}"
        except Exception as exc:  # a bus error: say it, keep the session
            message = f"! {type(exc).__name__}: {exc}"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `teach` command."""
    from colonypick.services.common.args import add_bus_flags

    p = subparsers.add_parser(
        "teach", help="jog the arm from the keyboard; record the plate centre, the agar height "
        "and a destination's A1 and H12 into the station file",
    )  # fmt: skip
    p.add_argument("--destination", default="plate-1", metavar="NAME",
                   help="the 96-well destination plate that a / h teach")  # fmt: skip
    add_bus_flags(p)
    p.set_defaults(func=cmd_teach)


def cmd_teach(args: argparse.Namespace) -> int:
    """Run the keyboard loop on a live station; write to the station file on `w`."""
    import curses

    from colonypick.services.common.args import bus_config
    from colonypick.services.common.config import ConfigError, config_file, load_config
    from colonypick.services.orchestrator.config import OrchestratorConfig
    from colonypick.station import Station

    path = config_file(args.config)
    if path is None:
        print("error: teach writes into a station file: give --config FILE (or set "
              "COLONYPICK_CONFIG); config/station.example.yaml is one to start from",
              file=sys.stderr)  # fmt: skip
        return ExitCode.USAGE
    try:
        cfg = load_config(OrchestratorConfig, path, "orchestrator")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    if not sys.stdin.isatty():
        print("error: teach needs a terminal (it reads single keys)", file=sys.stderr)
        return ExitCode.USAGE
    try:
        station = Station(connect=bus_config(args), timeout_s=10.0).open()
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    with station:
        teacher = Teacher(station, cfg, args.destination)
        try:
            teacher.joints()
        except TeachError as exc:
            print(f"error: {exc}", file=sys.stderr)
            teacher.close()
            return ExitCode.NO_REPLY
        try:
            code = int(curses.wrapper(_loop, teacher, path))
        except KeyboardInterrupt:
            code = ExitCode.INTERRUPTED
        finally:
            teacher.close()
    for name, label in LABELS.items():
        p = teacher.taught.points.get(name)
        if p:
            print(f"{label}: {_mm(p)}", file=sys.stderr)
    return code
