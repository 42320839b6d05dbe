"""The `colonypick` command.

Top-level commands: `router`, `query`, `status`, `schemas`, `serve NAME`, `secure init | issue`
(`colonypick.secure`: the lab's CA and the deny-by-default router config), and the groups each
service contributes (`vision`, `ik`, `arm`, `camera`) plus `up`, `run`, `demo`, `pause`, `resume`,
`abort` and `stop` from `colonypick.stack.cli`. Service modules are imported lazily so a machine
with only some extras installed still runs the commands it has.

Conventions, kept in one place for the whole tree: every parser is a `CliParser` (defaults shown in
`--help`, usage errors exit 64); `--version`; a command given `--json` writes only its JSON object
to stdout (`colonypick.services.common.output`), its progress and logs to stderr.

Exit codes: `colonypick.services.common.exitcodes.ExitCode` (0 ok, 1 error reply, 2 no reply or
timeout, 3 cannot connect, 64 bad command line or configuration, 130 Ctrl-C).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

from colonypick import __version__
from colonypick.schemas.keys import PREFIX, SERVICES
from colonypick.services.common.args import add_bus_flags, bus_config
from colonypick.services.common.exitcodes import USAGE, ExitCode
from colonypick.services.common.output import json_only, print_json

log = logging.getLogger(__name__)

GROUP_MODULES = (
    "colonypick.services.vision.cli",
    "colonypick.services.ik.cli",
    "colonypick.services.arm.cli",
    "colonypick.services.camera.cli",
    "colonypick.stack.destinations",
    "colonypick.stack.report",
    "colonypick.stack.teach",
    "colonypick.view.cli",
)
TOP_LEVEL_MODULE = "colonypick.stack.cli"


def _full_key(key: str, station: str) -> str:
    if key.startswith(PREFIX + "/"):
        return key
    return f"{PREFIX}/{station}/{key.lstrip('/')}"


def cmd_router(args: argparse.Namespace) -> int:
    """Run a Zenoh router in this process until SIGINT/SIGTERM."""
    import zenoh

    from colonypick.services.common.bus import BusConfig, zenoh_config

    # a Zenoh file (TLS, access control) keeps its own endpoints unless --listen is given
    listen = args.listen or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    cfg = BusConfig(mode="router", listen=listen, connect=args.connect or [],
                    zenoh_config=args.zenoh_config)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s [router] %(levelname)s %(message)s")
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    try:
        session = zenoh.open(zenoh_config(cfg))
    except Exception as exc:
        print(f"error: cannot start the router on {listen}: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    with session:
        where = " ".join(listen) if listen else f"the endpoints of {args.zenoh_config}"
        print(f"colonypick router listening on {where}", flush=True)
        while not stop.is_set():
            stop.wait(0.5)
    return ExitCode.OK


def cmd_query(args: argparse.Namespace) -> int:
    """Send one query and print the reply JSON."""
    import zenoh

    from colonypick.services.common.bus import BusError, open_session

    try:
        cfg = bus_config(args)
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    key = _full_key(args.key, cfg.station)
    body = args.json if args.json is not None else "{}"
    if body.startswith("@"):
        body = Path(body[1:]).read_text()
    blob = Path(args.file).read_bytes() if args.file else None
    try:
        session = open_session(cfg)
    except BusError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    with session:
        kwargs: dict[str, Any] = {"timeout": args.timeout}
        if blob is not None:
            kwargs["payload"] = blob
            kwargs["attachment"] = body.encode()
        else:
            kwargs["payload"] = body.encode()
        start = time.monotonic()
        for reply in session.get(key, **kwargs):
            if reply.ok is not None:
                sample = reply.ok
                att = sample.attachment
                payload = bytes(sample.payload.to_bytes())
                text = bytes(att.to_bytes()) if att is not None else payload
                if att is not None and args.out:
                    Path(args.out).write_bytes(payload)
                try:
                    print_json(json.loads(text), indent=2)
                except ValueError:
                    print(text.decode("utf-8", "replace"))
                if att is not None and not args.out:
                    print(
                        f"({len(payload)} bytes of payload; save them with --out FILE)",
                        file=sys.stderr,
                    )
                return ExitCode.OK
            err = bytes(reply.err.payload.to_bytes()) if reply.err is not None else b""
            try:
                print_json(json.loads(err), indent=2)
                return ExitCode.ERROR
            except ValueError:
                message = err.decode("utf-8", "replace")
                if message.strip().lower() == "timeout":
                    print(f"error: no reply from {key} within {args.timeout} s", file=sys.stderr)
                    return ExitCode.NO_REPLY
                print_json({"code": "internal", "message": message}, indent=2)
                return ExitCode.ERROR
        elapsed = time.monotonic() - start
        what = "timed out" if elapsed >= args.timeout * 0.95 else "no service answers"
        print(f"error: {key}: {what}", file=sys.stderr)
        _ = zenoh
        return ExitCode.NO_REPLY


def cmd_status(args: argparse.Namespace) -> int:
    """List the live services of a station."""
    from colonypick.station import Station

    try:
        station = Station(connect=bus_config(args)).open()
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    with station:
        services = station.services(args.timeout)
    if args.json:
        print_json({"station": station.station, "services": services})
        return ExitCode.OK
    if not services:
        print(f"station {station.station}: no live services")
        return ExitCode.OK
    print(f"station {station.station}:")
    for s in services:
        up = f"{s.get('uptime_s', 0):.0f} s" if "uptime_s" in s else "?"
        print(f"  {s['service']:<13} host={s.get('host', '?')} pid={s.get('pid', '?')} up {up}")
    missing = [n for n in SERVICES if n not in {s["service"] for s in services}]
    if missing:
        print(f"  not running: {', '.join(missing)}")
    return ExitCode.OK


def cmd_schemas(args: argparse.Namespace) -> int:
    """Write the JSON Schema of every message model to a folder."""
    from colonypick.schemas.registry import ENDPOINTS, all_models

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    models = all_models()
    for name, model in models.items():
        (out / f"{name}.json").write_text(json.dumps(model.model_json_schema(), indent=2))
    index = {
        ep: {"request": req.__name__ if req else None, "reply": rep.__name__ if rep else None}
        for ep, (req, rep) in ENDPOINTS.items()
    }
    (out / "endpoints.json").write_text(json.dumps(index, indent=2))
    print(f"wrote {len(models)} schemas and endpoints.json to {out}")
    return ExitCode.OK


def cmd_serve(args: argparse.Namespace) -> int:
    """Run one service: `colonypick serve NAME`."""
    try:
        module = importlib.import_module(f"colonypick.services.{args.name}.service")
    except ImportError as exc:
        print(
            f"error: the {args.name} service is not available here ({exc}); "
            f"install it with: pip install 'colonypick[{args.name}]'",
            file=sys.stderr,
        )
        return ExitCode.ERROR
    from colonypick.services.common.config import ConfigError

    try:
        return int(module.main(args))
    except ConfigError as exc:  # every service's config errors end the same way
        print(f"error: {exc}", file=sys.stderr)
        return USAGE


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """`ArgumentDefaultsHelpFormatter` that leaves out the defaults that say nothing.

    A flag's `False` and an unset `None` are not shown; every other default is, even on an option
    without a help text (`_add_flags_recursive` gives it one).
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or action.nargs == 0:
            return action.help
        return super()._get_help_string(action)


class CliParser(argparse.ArgumentParser):
    """The parser class of the whole tree: defaults in `--help`, usage errors exit 64.

    `add_subparsers` makes its sub-parsers of the parent's class, so every command and group
    (the services' too) is a `CliParser`; `build_parser` checks it.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        """An `ArgumentParser` with the `DefaultsFormatter` unless told otherwise."""
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        """Print the usage and the error on stderr; exit `ExitCode.USAGE` (64), never 2."""
        self.print_usage(sys.stderr)
        self.exit(ExitCode.USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The whole command tree."""
    parser = CliParser(
        prog="colonypick",
        description="Colony picker: a hobby arm, a USB camera and a syringe, as Zenoh services.",
        epilog="exit codes: 0 ok, 1 error reply or failed run, 2 no reply, 3 cannot connect, "
        "64 bad command line or configuration, 130 interrupted",
    )
    parser.add_argument("--version", action="version", version=f"colonypick {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("router", help="run a Zenoh router in-process")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config (TLS, access control: docs/deployment.md), applied "
                   "before --listen/--connect")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("query", help="send one query and print the reply JSON")
    p.add_argument("key", help="key, e.g. ik/info or colonypick/local/ik/info")
    p.add_argument("json", nargs="?", default=None, help="request JSON (or @file.json); default {}")
    p.add_argument("--file", default=None, help="send this file's bytes as the payload (images)")
    p.add_argument("--out", default=None, help="save a binary reply payload to this file")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply")
    p.set_defaults(func=cmd_query)

    p = sub.add_parser("status", help="list the live services of a station")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds per query")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("schemas", help="export the JSON Schema of every message")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_schemas)

    p = sub.add_parser("serve", help="run one service")
    p.add_argument("name", choices=SERVICES)
    p.add_argument("--sim", action="store_true", help="use the simulated device (arm, camera)")
    p.set_defaults(func=cmd_serve)

    from colonypick.secure import register as register_secure

    register_secure(sub)

    for mod_name in GROUP_MODULES:
        try:
            importlib.import_module(mod_name).register(sub)
        except ImportError as exc:
            log.debug("command group %s unavailable: %s", mod_name, exc)
    try:
        importlib.import_module(TOP_LEVEL_MODULE).register_top_level(sub)
    except ImportError as exc:
        log.debug("up/run/demo unavailable: %s", exc)

    for action in list(sub.choices.values()):
        _add_flags_recursive(action)
    return parser


def _add_flags_recursive(parser: argparse.ArgumentParser) -> None:
    """Bus flags on every leaf command; every parser of the tree held to `CliParser`'s ways."""
    if not isinstance(parser, CliParser):
        raise TypeError(f"{parser.prog}: a command parser must be a CliParser")
    if parser.formatter_class is argparse.HelpFormatter:
        parser.formatter_class = DefaultsFormatter
    for action in parser._actions:
        if action.help is None and action.option_strings and action.default not in (None, False):
            action.help = "default: %(default)s"  # an option without help still shows it
    children = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not children:
        if not parser.prog.startswith(f"{parser.prog.split()[0]} secure "):  # files, no bus
            add_bus_flags(parser)
        return
    for group in children:
        for child in group.choices.values():
            _add_flags_recursive(child)


def walk_parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """`parser` and every sub-parser under it, depth first."""
    found = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):
                found += walk_parsers(child)
    return found


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `colonypick` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verbose:
        logging.basicConfig(level=logging.DEBUG)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return USAGE
    try:
        if getattr(args, "json", None) is True:  # `query`'s positional `json` is its request
            with json_only():
                return int(func(args) or ExitCode.OK)
        return int(func(args) or ExitCode.OK)
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
