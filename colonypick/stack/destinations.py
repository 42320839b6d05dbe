"""`colonypick destinations list | show NAME | retire NAME`: the station's named destinations.

Asked of the orchestrator over the bus (`orchestrator/destinations`), not read from the journal
file: the orchestrator knows the destinations' layouts (the station config) and owns the
journal, which may be on another machine, and it refuses to retire a plate a run is dispensing
into. A 96-well plate is filled row-major (A1, A2, ... A12, B1, ... H12, the plate-reader order),
a dish's spots are S1, S2, ...
"""

from __future__ import annotations

import argparse

from colonypick.services.common.exitcodes import ExitCode
from colonypick.services.common.output import print_json


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `destinations` command group."""
    p = subparsers.add_parser(
        "destinations", help="named destination plates and dishes: used wells, retire a plate"
    )
    sub = p.add_subparsers(dest="destinations_command", metavar="COMMAND", required=True)
    c = sub.add_parser("list", help="every destination with its kind and used wells")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply")
    c.set_defaults(func=cmd_destinations, action="list", name=None)
    for action, text in (
        ("show", "the used wells (run, colony) and the free wells of one destination"),
        ("retire", "the plate was taken away: a new empty plate of that name starts at A1"),
    ):
        c = sub.add_parser(action, help=text)
        c.add_argument("name", help="destination name (station config), e.g. plate-1")
        c.add_argument("--json", action="store_true", help="print one JSON object")
        c.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply")
        c.set_defaults(func=cmd_destinations, action=action)


def cmd_destinations(args: argparse.Namespace) -> int:
    """Ask orchestrator/destinations and print the answer (text, or JSON with `--json`)."""
    from colonypick.stack.cli import with_station

    reply, code = with_station(
        args, "the orchestrator", lambda st: st.destinations(args.action, args.name)
    )
    if reply is None:
        return code
    if args.json:
        print_json(reply.model_dump(mode="json"))  # stdout holds only this with --json
        return ExitCode.OK
    print(format_reply(args.action, reply))
    return ExitCode.OK


def format_reply(action: str, reply: object) -> str:
    """The text a person reads for a `list`, `show` or `retire` reply."""
    from colonypick.schemas.orchestrator import DestinationsReply

    assert isinstance(reply, DestinationsReply)
    lines: list[str] = []
    if action == "retire" and reply.destinations:
        d = reply.destinations[0]
        lines.append(
            f"retired plate {d.plate - 1} of {d.name} ({reply.retired_wells} used wells kept in "
            f"the journal); plate {d.plate} starts at {d.next_well}"
        )
        return "\n".join(lines)
    for d in reply.destinations:
        nxt = d.next_well or "none: full, retire it or choose another"
        lines.append(
            f"{d.name}{' (default)' if d.default else ''}: {d.kind}, plate {d.plate}, "
            f"{d.n_used}/{d.n_wells} wells used, next {nxt}"
        )
        if action == "show":
            used = ", ".join(f"{w.well} (run {w.run_id} colony {w.colony_id})" for w in d.used)
            lines.append(f"  used: {used or '-'}")
            lines.append(f"  free: {' '.join(d.free) or '-'}")
    return "\n".join(lines)
