"""`colonypick view [--port 8080] [--host 127.0.0.1]`: serve the station's live page."""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
from pathlib import Path

from colonypick.services.common.exitcodes import ExitCode


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `view` command."""
    from colonypick.services.common.args import add_bus_flags

    p = subparsers.add_parser(
        "view", help="a web page of the station: camera, overlay, progress, controls, stop",
    )  # fmt: skip
    p.add_argument("--port", type=int, default=8080, help="HTTP port")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on; off loopback the page needs the printed token")
    p.add_argument("--token", default=None,
                   help="the page's token (default: a new random one when not on loopback)")
    add_bus_flags(p)
    p.set_defaults(func=cmd_view)


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def cmd_view(args: argparse.Namespace) -> int:
    """Open the bus session, build the app, serve it until Ctrl-C."""
    import uvicorn

    from colonypick.services.common.args import bus_config
    from colonypick.services.common.bus import BusError, open_session
    from colonypick.services.common.config import ConfigError, config_file, load_config
    from colonypick.services.orchestrator.config import OrchestratorConfig
    from colonypick.view.server import Hub, create_app, new_token

    logging.basicConfig(level=logging.INFO, format="%(asctime)s [view] %(levelname)s %(message)s")
    if not 0 < args.port < 65536:
        print(f"error: --port {args.port} is not a TCP port", file=sys.stderr)
        return ExitCode.USAGE
    try:
        cfg = load_config(OrchestratorConfig, args.config, "orchestrator")
        bus = bus_config(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    token = args.token or (None if _loopback(args.host) else new_token())
    try:
        session = open_session(bus)
    except BusError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.NO_CONNECT
    runs_dir = Path(cfg.runs_dir)
    journal = Path(cfg.journal_file())
    hub = Hub(session, bus.station, runs_dir.resolve(), journal.resolve(), cfg.destinations)
    hosts = (
        {f"{h}:{args.port}" for h in ("127.0.0.1", "localhost", "[::1]")}
        if _loopback(args.host)
        else None
    )
    app = create_app(hub, token, hosts)
    shown = "localhost" if _loopback(args.host) else args.host
    if args.host in ("0.0.0.0", "::", ""):
        import socket

        shown = socket.getfqdn() or socket.gethostname()  # an address a phone can open
    url = f"http://{shown}:{args.port}/" + (f"?token={token}" if token else "")
    where = config_file(args.config)
    print(f"colonypick view of station {bus.station}: open {url}"
          f"{f' (records from {runs_dir})' if where or runs_dir.is_dir() else ''}",
          flush=True)  # fmt: skip
    server = uvicorn.Server(
        uvicorn.Config(app, host=args.host, port=args.port, log_level="warning", lifespan="off")
    )
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        hub.close()
        session.close()
    return ExitCode.OK
