"""`colonypick report RUN_ID [--out DIR]`: write a run's record again from the journal.

The orchestrator writes `runs/<id>/` itself when a run ends (`report.html`, `report.md`,
`picks.csv`, `plate_map.csv`, `plate_map.png`, `run.json`, the overlay). This command rebuilds
it at any time, from the journal file alone, on the machine that holds the journal (the
orchestrator's): after a crash, for a run that ended before the record existed, or into another
folder to send. `colonypick report --list` names the journal's runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from colonypick.services.common.exitcodes import ExitCode
from colonypick.services.common.output import print_json


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `report` command."""
    p = subparsers.add_parser(
        "report", help="write a run's record (HTML, CSVs, plate map) again from the journal"
    )
    p.add_argument("run_id", nargs="?", default=None, metavar="RUN_ID",
                   help="the run (see --list); default: the journal's last run")  # fmt: skip
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder to write into (default: the station's runs_dir/RUN_ID)")
    p.add_argument("--config", default=None, help="station YAML config file (journal, layouts)")
    p.add_argument("--journal", default=None, metavar="FILE",
                   help="the SQLite journal (default: the station config's)")  # fmt: skip
    p.add_argument("--list", action="store_true", help="list the journal's runs and exit")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    """Rebuild the record of one run; print the folder (or the runs with --list)."""
    from colonypick.services.common.config import ConfigError, load_config
    from colonypick.services.orchestrator.config import OrchestratorConfig
    from colonypick.services.orchestrator.journal import (
        Journal,
        JournalError,
        JournalInUse,
        JournalLock,
    )
    from colonypick.services.orchestrator.report import write_report

    try:
        cfg = load_config(OrchestratorConfig, args.config, "orchestrator")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    path = Path(args.journal or cfg.journal_file())
    if not path.is_file():
        print(f"error: no journal at {path} (give --journal FILE or --config)", file=sys.stderr)
        return ExitCode.USAGE
    # read-only beside a live orchestrator; with none, this reader may open it as one would
    # (an archived journal of an older schema is migrated, as before)
    lock: JournalLock | None
    try:
        lock = JournalLock(path)
    except (JournalInUse, OSError):
        lock = None
    try:
        journal = Journal(path, readonly=lock is None)
    except JournalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if lock is not None:
            lock.close()
        return ExitCode.ERROR
    try:
        runs = journal.runs()
        if args.list:
            rows = [
                {"run_id": r.run_id, "station": r.station, "state": r.state,
                 "plate": r.request.get("plate"), "picked": journal.counts(r.run_id)["picked"]}
                for r in runs
            ]  # fmt: skip
            if args.json:
                print_json({"journal": str(path), "runs": rows})
            else:
                for r in rows:
                    print(f"{r['run_id']}  {r['state']:<8} plate {r['plate']}, "
                          f"picked {r['picked']}")  # fmt: skip
            return ExitCode.OK
        run_id = args.run_id or (runs[-1].run_id if runs else None)
        if run_id is None:
            print(f"error: the journal {path} holds no run", file=sys.stderr)
            return ExitCode.ERROR
        try:
            report = write_report(
                journal, run_id, cfg.runs_dir, layouts=cfg.destinations, out=args.out
            )
        except JournalError as exc:
            print(f"error: {exc} (colonypick report --list names the runs)", file=sys.stderr)
            return ExitCode.ERROR
    finally:
        journal.close()
        if lock is not None:
            lock.close()
    folder = report.parent.resolve()
    if args.json:
        print_json({"run_id": run_id, "folder": str(folder),
                    "html": str(folder / "report.html")})  # fmt: skip
    else:
        print(f"run {run_id}: record in {folder} (open {folder / 'report.html'})")
    return ExitCode.OK
