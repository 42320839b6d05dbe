"""`colonypick up`, `colonypick run` and `colonypick demo`.

- `up [--sim]`: the router and every service as child processes (`colonypick.stack.supervisor`),
  logs prefixed by service, restarts with backoff, all stopped on Ctrl-C / SIGTERM.
- `run`: start a picking run on a live stack, show a progress bar, wait for the end.
- `demo [--json]`: `up --sim`, the default scene's plate picked, a report in `runs/<id>/`,
  everything stopped; with `--json` the last stdout line is the figures as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from colonypick.schemas.keys import SERVICES
from colonypick.services.common.exitcodes import USAGE, ExitCode

logger = logging.getLogger(__name__)



def register_top_level(subparsers: argparse._SubParsersAction) -> None:
    """Add the `up`, `run` and `demo` commands to the main CLI."""
    p = subparsers.add_parser("up", help="start the router and every service on this machine")
    p.add_argument("--sim", action="store_true", help="simulated arm (simavr) and camera")
    p.add_argument("--port", type=int, default=7447, help="router TCP port on 127.0.0.1")
    p.add_argument(
        "--services",
        default=None,
        help=f"comma-separated subset of {','.join(SERVICES)} (default: all)",
    )
    p.set_defaults(func=cmd_up)

    p = subparsers.add_parser("run", help="start a picking run on a live stack and wait for it")
    p.add_argument("--plate", default="plate", help="name of the source plate (journal)")
    p.add_argument("--strategy", choices=["inscribed", "centroid"], default="inscribed")
    p.add_argument("--destination", default=None, metavar="NAME", help="destination (config)")
    p.add_argument("--max-colonies", type=int, default=None, help="pick at most this many")
    p.add_argument("--no-wait", action="store_true", help="return once the run has started")
    p.add_argument("--timeout", type=float, default=3600.0, help="give up waiting after [s]")
    p.add_argument("--json", action="store_true", help="print the final status as JSON last")
    p.set_defaults(func=cmd_run)

    p = subparsers.add_parser("demo", help="pick a full simulated plate end to end, with a report")
    p.add_argument("--json", action="store_true", help="print the figures as JSON last")
    p.add_argument("--scene", default=None, help="scene file (default: the built-in scene)")
    p.add_argument("--runs-dir", default="runs", help="where the report goes")
    p.add_argument("--port", type=int, default=None, help="router port (default: a free one)")
    p.add_argument("--timeout", type=float, default=900.0, help="give up after [s]")
    p.add_argument("--quiet", action="store_true", help="do not copy the services' logs")
    p.set_defaults(func=cmd_demo)


# up -----------------------------------------------------------------------------------------------


def cmd_up(args: argparse.Namespace) -> int:
    """Run the whole stack under the supervisor until Ctrl-C / SIGTERM."""
    from colonypick.stack.supervisor import STACK_SERVICES, Supervisor, stack_specs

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
    specs = stack_specs(
        args.port,
        station=args.station or "local",
        config=args.config,
        sim=args.sim,
        services=services,
    )
    print(
        f"colonypick up: router on tcp/127.0.0.1:{args.port}, services {', '.join(services)}"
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
    from colonypick.stack.progress import RunProgress
    from colonypick.station import (
        BusError,
        CallError,
        NoReply,
        RemoteError,
        RunTimeout,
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
                "this run's --plate/--strategy/--destination/--max-colonies were not applied "
                "(`colonypick query orchestrator/control '{\"action\": \"abort\"}'` drops it)",
                file=sys.stderr,
            )
        else:
            print(f"run {rep.run_id} started", file=sys.stderr)
        if args.no_wait:
            if args.json:
                print(rep.model_dump_json())
            return ExitCode.OK
        try:
            with RunProgress() as bar:
                st = station.wait(rep.run_id, timeout_s=args.timeout, on_status=bar)
        except RunTimeout as exc:
            if exc.last is None:
                print("error: no status from the orchestrator", file=sys.stderr)
                return ExitCode.NO_REPLY
            st = exc.last
        except NoReply as exc:
            print(f"error: {exc}", file=sys.stderr)
            return ExitCode.NO_REPLY
    print(
        f"run {rep.run_id}: {st.state}: {st.reason or ''} (picked {st.counts.picked}, "
        f"failed {st.counts.failed} of {st.counts.pickable} pickable)",
        file=sys.stderr,
    )
    if args.json:
        print(st.model_dump_json())
    return ExitCode.OK if st.state == "DONE" else ExitCode.ERROR


# demo ---------------------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace) -> int:
    """`up --sim`, one full plate picked, a report, everything stopped."""
    from colonypick.stack.demo import DemoError, run_demo

    logging.basicConfig(level=logging.INFO, format="%(asctime)s [demo] %(levelname)s %(message)s")
    try:
        figures = run_demo(
            scene_path=args.scene,
            runs_dir=args.runs_dir,
            port=args.port,
            timeout_s=args.timeout,
            log_children=not args.quiet,
            station=args.station or "local",
        )
    except DemoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if args.json:
            print(json.dumps({"error": str(exc)}))
        return ExitCode.ERROR
    ok = figures["pickable"] > 0 and figures["picked"] == figures["pickable"]
    print(
        f"demo: picked {figures['picked']} of {figures['pickable']} pickable colonies "
        f"({figures['colonies_in_scene']} in the scene), inside rate {figures['inside_rate']}, "
        f"mean error {figures['pick_error_mm_mean']} mm, touching colonies picked "
        f"{figures['touching_picked']} of {figures['touching_in_scene']}; "
        f"report {figures['report']}",
        file=sys.stderr,
    )
    if args.json:
        print(json.dumps(figures))
    return ExitCode.OK if ok else ExitCode.ERROR
