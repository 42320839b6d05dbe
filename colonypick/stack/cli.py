"""`colonypick up`, `colonypick run` and `colonypick demo`.

- `up [--sim] [--secure DIR]`: the router and every service as child processes
  (`colonypick.stack.supervisor`), logs prefixed by service, restarts with backoff, all stopped on
  Ctrl-C / SIGTERM; with `--secure`, mTLS and the access control of `colonypick secure init`.
- `run`: start a picking run on a live stack, show a progress bar, wait for the end; Ctrl-C pauses
  the run (the orchestrator stops at its next safe point: needle up, between colonies) and asks
  resume or abort.
- `pause`, `resume`, `abort`: control the station's run (`orchestrator/control`); `stop` halts the
  arm at once (`arm/stop`). Each prints the resulting state (`--json`: the status as JSON).
- `demo [--json]`: `up --sim`, the default scene's plate picked, a report in `runs/<id>/`,
  everything stopped; with `--json` the last stdout line is the figures as one JSON object.
  `--rig realistic [--rig-seed N]` runs it on a rig with errors (calibrated in the loop first
  unless `--no-calibrate`), `--scenes K [--seed S]` on K random scenes (`colonypick.stack.demo`).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from colonypick.schemas.keys import SERVICES
from colonypick.services.common.exitcodes import USAGE, ExitCode
from colonypick.services.common.output import print_json
from colonypick.services.common.select import SELECT_HELP, selection_arg

if TYPE_CHECKING:
    from colonypick.schemas.orchestrator import StatusReply
    from colonypick.station import Station

T = TypeVar("T")

logger = logging.getLogger(__name__)

# How long `pause`/`abort` (and Ctrl-C in `run`) wait for the orchestrator to reach the state.
SETTLE_TIMEOUT_S = 60.0

def register_top_level(subparsers: argparse._SubParsersAction) -> None:
    """Add the `up`, `run` and `demo` commands to the main CLI."""
    p = subparsers.add_parser("up", help="start the router and every service on this machine")
    p.add_argument("--sim", action="store_true", help="simulated arm (simavr) and camera")
    p.add_argument("--port", type=int, default=7447, help="router TCP port on 127.0.0.1")
    p.add_argument("--secure", default=None, metavar="DIR",
                   help="run with the files of `colonypick secure init --dir DIR`: the router's "
                   "mTLS and deny-by-default access control, each service as its own identity")
    p.add_argument(
        "--services",
        default=None,
        help=f"comma-separated subset of {','.join(SERVICES)} (default: all)",
    )
    p.set_defaults(func=cmd_up)

    p = subparsers.add_parser("run", help="start a picking run on a live stack and wait for it")
    p.add_argument("--plate", default="plate", help="name of the source plate (journal)")
    p.add_argument("--strategy", choices=["inscribed", "centroid"], default="inscribed")
    p.add_argument("--destination", default=None, metavar="NAME",
                   help="destination by name (the station config's; default: its default one)")
    p.add_argument("--max-colonies", type=int, default=None, help="pick at most this many")
    p.add_argument("--select", type=selection_arg, default=None, metavar="EXPR", help=SELECT_HELP)
    p.add_argument("--dry-run", action="store_true",
                   help="hover, capture, segment, select and plan, write the record with the "
                   "plan; pick nothing (the arm goes no further than the hover pose)")
    p.add_argument("--no-wait", action="store_true", help="return once the run has started")
    p.add_argument("--timeout", type=float, default=3600.0, help="give up waiting after [s]")
    p.add_argument("--json", action="store_true", help="print the final status as JSON last")
    p.set_defaults(func=cmd_run)

    for action, what in (
        ("pause", "pause the station's run at its next safe point (needle up); print the state"),
        ("resume", "resume the paused (or faulted) run; print the state"),
        ("abort", "abort the station's run (the colonies left are skipped); print the state"),
    ):
        p = subparsers.add_parser(action, help=what)
        p.add_argument("--json", action="store_true", help="print the status as JSON")
        p.add_argument("--timeout", type=float, default=SETTLE_TIMEOUT_S,
                       help="wait this long for the run to reach the state [s]")
        p.set_defaults(func=cmd_control, action=action)

    p = subparsers.add_parser("stop", help="halt the arm at once (arm/stop): every servo holds")
    p.add_argument("--json", action="store_true", help="print the joints as JSON")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the arm")
    p.set_defaults(func=cmd_stop)

    p = subparsers.add_parser("demo", help="pick a full simulated plate end to end, with a report")
    p.add_argument("--json", action="store_true", help="print the figures as JSON last")
    p.add_argument("--scene", default=None,
                   help="scene: a file, or a shipped one by name (default, blue-white; "
                   "default: default)")
    p.add_argument("--select", type=selection_arg, default=None, metavar="EXPR",
                   help=SELECT_HELP + "; the JSON then says how many the scene's truth selects "
                   "(selected) and how many picks missed it (picked_not_selected, must be 0)")
    p.add_argument("--runs-dir", default="runs", help="where the report goes")
    p.add_argument("--port", type=int, default=None, help="router port (default: a free one)")
    p.add_argument("--timeout", type=float, default=900.0, help="give up after [s]")
    p.add_argument("--quiet", action="store_true", help="do not copy the services' logs")
    p.add_argument("--rig", choices=("ideal", "realistic"), default="ideal",
                   help="the simulated rig: ideal (exact) or realistic (the errors of hobby "
                   "hardware drawn from --rig-seed; docs/architecture.md, The imperfect rig)")
    p.add_argument("--rig-seed", type=nonnegative_int, default=0, metavar="N",
                   help="seed of the realistic rig's errors")
    p.add_argument("--calibrate", action=argparse.BooleanOptionalAction, default=None,
                   help="calibrate in the loop first (a nominal pass, calibration, the run); "
                   "default: on for --rig realistic, off for ideal")
    p.add_argument("--scenes", type=positive_int, default=None, metavar="K",
                   help="run K random scenes (random_scene seeds --seed..--seed+K-1), figures "
                   "per scene and over all; not with --scene")
    p.add_argument("--seed", type=nonnegative_int, default=0, metavar="S",
                   help="first random scene seed of --scenes")
    p.set_defaults(func=cmd_demo)


# up -----------------------------------------------------------------------------------------------


def config_problem(path: str | None, services: tuple[str, ...]) -> str | None:
    """Why the station file (or `COLONYPICK_CONFIG`'s) cannot run `services`; None if it can.

    Checked before any child starts: a bad file would make every service exit at start-up and
    the supervisor restart them in a loop.
    """
    from colonypick.services.common.config import ConfigError, load_config
    from colonypick.stack.supervisor import config_models

    models = config_models()
    for name in services:
        if name not in models:
            continue
        try:
            load_config(models[name], path, name)
        except ConfigError as exc:
            return str(exc)
    return None


def cmd_up(args: argparse.Namespace) -> int:
    """Run the whole stack under the supervisor until Ctrl-C / SIGTERM."""
    from colonypick.stack.supervisor import (
        STACK_SERVICES,
        Supervisor,
        port_taken,
        secure_problem,
        stack_specs,
    )

    logging.basicConfig(level=logging.INFO, format="%(asctime)s [up] %(levelname)s %(message)s")
    services = STACK_SERVICES
    if args.services:
        services = tuple(s.strip() for s in args.services.split(",") if s.strip())
        unknown = sorted(set(services) - set(STACK_SERVICES))
        if unknown:
            print(
                f"error: unknown services {unknown}; choose from {STACK_SERVICES}", file=sys.stderr
            )
            return USAGE
    problem = config_problem(args.config, services)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return USAGE
    if args.config is not None:
        # the children get the same file however they resolve a relative name
        args.config = str(Path(args.config).resolve())
    if args.secure is not None:
        problem = secure_problem(args.secure, services, args.station or "local")
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return USAGE
    if port_taken(args.port):
        # without its router, the services would join the one already there: two stacks, two
        # orchestrators on one station
        print(
            f"error: port {args.port} on 127.0.0.1 is taken: is a stack up already? "
            f"(colonypick status --connect tcp/127.0.0.1:{args.port}); "
            "another port: --port N",
            file=sys.stderr,
        )
        return ExitCode.ERROR
    specs = stack_specs(
        args.port,
        station=args.station or "local",
        config=args.config,
        sim=args.sim,
        services=services,
        secure=args.secure,
    )
    where = (f"tls/127.0.0.1:{args.port} (mTLS, access control of {args.secure}/router.json5; "
             f"connect as operator: --zenoh-config {args.secure}/operator.json5 --connect "
             f"tls/localhost:{args.port})" if args.secure else f"tcp/127.0.0.1:{args.port}")
    print(
        f"colonypick up: router on {where}, services {', '.join(services)}"
        f"{' (sim)' if args.sim else ''}; Ctrl-C stops everything",
        flush=True,
    )
    try:
        return Supervisor(specs).run_until_signal()
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR


# run ----------------------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    """Start a run (or resume the unfinished one) and wait for its end."""
    from colonypick.services.common.args import bus_config
    from colonypick.station import (
        BusError,
        CallError,
        RemoteError,
        Station,
    )

    try:
        station = Station(connect=bus_config(args), timeout_s=10.0).open()
    except (BusError, Exception) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    with station:
        try:
            rep = station.start_run(
                plate=args.plate,
                strategy=args.strategy,
                destination=args.destination,
                max_colonies=args.max_colonies,
                select=args.select,
                dry_run=args.dry_run,
            )
        except RemoteError as exc:
            print(f"error: {exc.error.code}: {exc.error.message}", file=sys.stderr)
            return ExitCode.ERROR
        except CallError as exc:
            print(f"error: the orchestrator does not answer: {exc}", file=sys.stderr)
            return ExitCode.NO_REPLY
        if rep.resumed:
            print(
                f"run {rep.run_id} resumed: the orchestrator finishes its unfinished run first; "
                "this run's --plate/--strategy/--destination/--max-colonies/--select were not "
                "applied (`colonypick abort` drops it)",
                file=sys.stderr,
            )
        else:
            print(f"run {rep.run_id} started", file=sys.stderr)
        if args.no_wait:
            if args.json:
                print_json(rep.model_dump_json())
            return ExitCode.OK
        code, st = _wait_run(station, rep.run_id, args.timeout)
        if st is None:
            return code
    print(
        f"run {rep.run_id}: {st.state}: {st.reason or ''} (picked {st.counts.picked}, "
        f"failed {st.counts.failed} of {st.counts.pickable} pickable)",
        file=sys.stderr,
    )
    if st.record:
        print(f"run record: {st.record}/report.html (on the orchestrator's machine)",
              file=sys.stderr)  # fmt: skip
    if args.json:
        print_json(run_json(st, rep.resumed))
    return code


def run_json(st: StatusReply, resumed: bool = False) -> dict[str, Any]:
    """`colonypick run --json`: the status with the figures a script wants on top.

    `planned`, `picked`, `resumed`, and `report` / `csv`: paths on the orchestrator's machine,
    None before the record is written; the status itself has `wells` (this run's wells).
    """
    return {
        **st.model_dump(mode="json"),
        "planned": st.counts.planned,
        "picked": st.counts.picked,
        "resumed": resumed,
        "report": f"{st.record}/report.html" if st.record else None,
        "csv": f"{st.record}/picks.csv" if st.record else None,
    }


def _wait_run(station: Station, run_id: str, timeout_s: float) -> tuple[int, StatusReply | None]:
    """Wait for the run's end with a progress bar; Ctrl-C pauses it and asks resume / abort.

    Returns the exit code and the last status (None when there is none to print).
    """
    from colonypick.stack.progress import RunProgress
    from colonypick.station import NoReply, RunTimeout

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with RunProgress() as bar:
                st = station.wait(
                    run_id, timeout_s=max(0.0, deadline - time.monotonic()), on_status=bar
                )
            return (ExitCode.OK if st.state == "DONE" else ExitCode.ERROR), st
        except RunTimeout as exc:
            if exc.last is None:
                print("error: no status from the orchestrator", file=sys.stderr)
                return ExitCode.NO_REPLY, None
            return ExitCode.ERROR, exc.last
        except NoReply as exc:
            print(f"error: {exc}", file=sys.stderr)
            return ExitCode.NO_REPLY, None
        except KeyboardInterrupt:
            pass
        verdict, now = _interrupted(station, run_id)
        if verdict == "ended" and now is not None:  # it ended before the pause took
            return (ExitCode.OK if now.state == "DONE" else ExitCode.ERROR), now
        if verdict != "resume":
            return ExitCode.INTERRUPTED, now


def _interrupted(station: Station, run_id: str) -> tuple[str, StatusReply | None]:
    """Ctrl-C in `run`: pause, then ask resume or abort (a second Ctrl-C aborts).

    Returns "resume", "abort", "paused" (no terminal to ask, or end of input: the run is left
    paused) or "ended" (it ended before the pause took) and the status to print.
    """
    from colonypick.station import CallError, run_ended

    print(
        f"\ninterrupted: pausing run {run_id}; the orchestrator stops at its next safe point "
        "(needle up, between colonies); Ctrl-C again aborts",
        file=sys.stderr, flush=True,
    )  # fmt: skip
    try:
        try:
            station.pause()
        except CallError as exc:
            print(f"error: cannot pause: {exc}", file=sys.stderr)
        st = settle(station, run_id, _halted)
        if st is not None and run_ended(st):
            print(f"run {run_id} ended meanwhile: {st.state}", file=sys.stderr)
            return "ended", st
        where = f"picked {st.counts.picked} of {st.counts.pickable}" if st else "no status"
        print(f"run {run_id} is {st.state if st else 'not paused'} ({where})", file=sys.stderr)
        if not sys.stdin.isatty():
            print(
                f"run {run_id} stays paused: `colonypick resume` goes on, `colonypick abort` "
                "ends it",
                file=sys.stderr,
            )
            return "paused", st
        while True:
            print("resume or abort? [r/a] ", end="", file=sys.stderr, flush=True)
            answer = sys.stdin.readline()
            if not answer:  # end of input: leave it paused
                print(f"\nrun {run_id} stays paused (`colonypick resume` / `abort`)",
                      file=sys.stderr)  # fmt: skip
                return "paused", st
            choice = answer.strip().lower()
            if choice in ("r", "resume"):
                station.resume()
                print(f"run {run_id} resumed", file=sys.stderr)
                return "resume", st
            if choice in ("a", "abort"):
                break
    except KeyboardInterrupt:
        print("\nCtrl-C again: aborting", file=sys.stderr)
    return "abort", _abort(station, run_id)


def _abort(station: Station, run_id: str) -> StatusReply | None:
    """Abort the run and wait until it has ended."""
    from colonypick.station import CallError, run_ended

    try:
        station.abort()
    except CallError as exc:
        print(f"error: cannot abort: {exc}", file=sys.stderr)
    st = settle(station, run_id, run_ended)
    print(f"run {run_id} aborted" if st and run_ended(st) else f"run {run_id}: abort sent",
          file=sys.stderr)  # fmt: skip
    return st


def settle(
    station: Station,
    run_id: str | None,
    reached: Any,
    timeout_s: float = SETTLE_TIMEOUT_S,
) -> StatusReply | None:
    """Poll the status until `reached(status)` or the run ends; the last status (None: none).

    `run_id` None follows whatever run the orchestrator reports.
    """
    from colonypick.station import CallError, run_ended

    end = time.monotonic() + timeout_s
    last: StatusReply | None = None
    while True:
        try:
            st = station.status(timeout_s=3.0)
            if run_id is None or st.run_id == run_id:
                last = st
                if reached(st) or run_ended(st):
                    return st
        except CallError:
            pass
        if time.monotonic() >= end:
            return last
        time.sleep(0.1)


OPERATOR_PAUSE = "paused by the operator"  # the orchestrator's reason for an operator's pause


def _halted(st: StatusReply) -> bool:
    """The run waits for the operator: PAUSED, or FAULT (which waits for resume or abort)."""
    return st.state in ("PAUSED", "FAULT")


# pause / resume / abort / stop --------------------------------------------------------------------


def with_station(
    args: argparse.Namespace, who: str, fn: Callable[[Station], T]
) -> tuple[T | None, ExitCode]:
    """Open the station of `args`, run `fn` on it, and map a failure to its exit code.

    Returns `(fn's result, OK)`, or `(None, code)` after printing why: NO_CONNECT when no router
    answers, ERROR for a typed error reply, NO_REPLY when `who` (the service asked) does not answer.
    """
    from colonypick.services.common.args import bus_config
    from colonypick.station import CallError, RemoteError, Station

    try:
        station = Station(connect=bus_config(args), timeout_s=min(10.0, args.timeout)).open()
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None, ExitCode.NO_CONNECT
    with station:
        try:
            return fn(station), ExitCode.OK
        except RemoteError as exc:
            print(f"error: {exc.error.code}: {exc.error.message}", file=sys.stderr)
            return None, ExitCode.ERROR
        except CallError as exc:
            print(f"error: {who} does not answer: {exc}", file=sys.stderr)
            return None, ExitCode.NO_REPLY


def cmd_control(args: argparse.Namespace) -> int:
    """`colonypick pause | resume | abort`: send it, wait for the state, print it."""
    from colonypick.station import run_ended

    wanted = {
        "pause": _halted,
        "abort": run_ended,
        # still PAUSED for another reason (a service is gone) is resumed as far as it goes
        "resume": lambda s: s.state != "PAUSED" or s.reason != OPERATOR_PAUSE,
    }[args.action]

    def act(station: Station) -> StatusReply:
        st = getattr(station, args.action)()
        return settle(station, st.run_id, wanted, timeout_s=args.timeout) or st

    now, code = with_station(args, "the orchestrator", act)
    if now is None:
        return code
    ok = wanted(now) or (args.action == "pause" and run_ended(now))
    if args.json:
        print_json(now.model_dump_json())
    else:
        counts = f"picked {now.counts.picked}, failed {now.counts.failed} of {now.counts.pickable}"
        print(f"run {now.run_id}: {now.state}{f': {now.reason}' if now.reason else ''} ({counts})")
    if not ok:
        print(f"error: {args.action}: the run is still {now.state} after {args.timeout:g} s",
              file=sys.stderr)  # fmt: skip
    return ExitCode.OK if ok else ExitCode.ERROR


def cmd_stop(args: argparse.Namespace) -> int:
    """`colonypick stop`: halt the arm at once; print the joints it holds."""
    rep, code = with_station(args, "the arm", lambda s: s.stop(timeout_s=args.timeout))
    if rep is None:
        return code
    if args.json:
        print_json(rep.model_dump_json())
    else:
        joints = ", ".join(f"{k} {v:+.4f}" for k, v in rep.joints.items())
        print(f"arm stopped, holding: {joints} [rad]")
    return ExitCode.OK


# demo ---------------------------------------------------------------------------------------------


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    v = nonnegative_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {v}")
    return v


def nonnegative_int(text: str) -> int:
    """An argparse type: an integer of at least 0."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, not {v}")
    return v


def cmd_demo(args: argparse.Namespace) -> int:
    """`up --sim`, one full plate picked (or `--scenes K` random ones), a report, all stopped."""
    from colonypick.sim.rig import draw_rig
    from colonypick.sim.scene import scene_path
    from colonypick.stack.demo import DemoError, run_demo, run_scenes

    if args.scenes is not None and args.scene is not None:
        print("error: --scenes draws its own scenes; give --scene or --scenes", file=sys.stderr)
        return USAGE
    if args.calibrate and args.rig == "ideal":
        print("error: --calibrate needs --rig realistic (the ideal rig has nothing to calibrate "
              "and its simulated arm publishes no truth to measure)", file=sys.stderr)  # fmt: skip
        return USAGE
    logging.basicConfig(level=logging.INFO, format="%(asctime)s [demo] %(levelname)s %(message)s")
    kwargs: dict[str, Any] = {
        "runs_dir": args.runs_dir, "select": args.select, "port": args.port,
        "timeout_s": args.timeout, "log_children": not args.quiet,
        "station": args.station or "local",
        "rig": draw_rig(args.rig, args.rig_seed), "calibrate": args.calibrate,
    }  # fmt: skip
    try:
        if args.scenes is not None:
            many = run_scenes(args.scenes, args.seed, **kwargs)
            figures = {**many["all"], "report": ", ".join(f["report"] for f in many["scenes"])}
        else:
            figures = run_demo(scene_path=scene_path(args.scene), **kwargs)
            many = None
    except DemoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if args.json:
            print_json({"error": str(exc)})
        return ExitCode.ERROR
    ok = figures["pickable"] > 0 and figures["picked"] == figures["pickable"]
    ok = ok and not figures.get("picked_not_selected")
    print(
        f"demo: picked {figures['picked']} of {figures['pickable']} pickable colonies "
        f"({figures['colonies_in_scene']} in the scene), inside rate {figures['inside_rate']}, "
        f"mean error {figures['pick_error_mm_mean']} mm, touching colonies picked "
        f"{figures['touching_picked']} of {figures['touching_in_scene']}, mixed picks "
        f"{figures['mixed_picks']}, isolated missed {figures['isolated_missed']}, target error "
        f"{figures['target_error_mm_mean']} mm (uncalibrated "
        f"{figures['target_error_mm_mean_uncalibrated']} mm); report {figures['report']}",
        file=sys.stderr,
    )
    if args.json:
        print_json(many if many is not None else figures)
    return ExitCode.OK if ok else ExitCode.ERROR
