"""`make mutants`: mutation testing of colonypick's safety code, in copies of the checkout.

    .venv/bin/python tools/mutants/run.py [--only tool,named,firmware] [--jobs 2] [--list]

Three parts (the lists are in `targets.py`):

1. tool: cosmic-ray's mutation operators (a selective set, `OPERATORS`) over the safety functions
   of the arm protocol, the joint map, IK acceptance, the journal's wells, vision's rim filter and
   the ACL's grants, each group against its fast tests;
2. named: the named Python mutants (the seven bugs of issue 17 and a few more), each against the
   tests that must kill it;
3. firmware: the C mutants of the firmware's safety checks, each applied to
   `firmware/src/main.c`, rebuilt, and run against the simavr tests of that check.

Everything happens in temporary copies of the checkout (tracked and untracked-not-ignored
files), one per job slot, whose `colonypick/` gets links to the mapped folders (`services`,
`schemas`, `firmware`, `robots`) so that `colonypick.services...` imports the copy and never the
editable install's checkout: the checkout is never mutated; Ctrl-C kills the running tests'
process groups and removes the copies. A kill is a test run that fails (or times out) against the
mutant where the same tests passed unmutated. The last stdout line is one JSON object: `total`,
`killed`, `survived` (each survivor: part, file, line, what the mutant does), per part, seconds.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from targets import FIRMWARE, GROUPS, NAMED, Group, Mutant

ROOT = Path(__file__).resolve().parents[2]
MAPPED = ("services", "schemas", "firmware", "robots")  # pyproject.toml's package-dir
PARTS = ("tool", "named", "firmware")

# A selective set of cosmic-ray's operators (its full set makes ~3800 mutants of these functions,
# most of them replacing an operator by every other one): negation, boundaries, constants, and
# one replacement per arithmetic and bitwise operator.
OPERATORS = re.compile(
    r"core/(AddNot|NumberReplacer|ReplaceAndWithOr|ReplaceOrWithAnd|ZeroIterationForLoop"
    r"|ReplaceTrueWithFalse|ReplaceFalseWithTrue|ReplaceUnaryOperator_Delete_\w+"
    r"|ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Eq_NotEq|NotEq_Eq|Is_IsNot|IsNot_Is"
    r"|In_NotIn|NotIn_In)"
    r"|ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul|BitAnd_BitOr|BitOr_BitAnd"
    r"|LShift_RShift|RShift_LShift|BitXor_BitOr|FloorDiv_Mul|Mod_FloorDiv))$"
)

_live: set[subprocess.Popen[str]] = set()
_live_lock = threading.Lock()
_stop = threading.Event()


def log(msg: str) -> None:
    """A progress line on stderr (stdout ends with the JSON summary)."""
    print(f"[mutants {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def make_copy(dst: Path) -> None:
    """Copy the checkout's files (tracked, and untracked but not ignored) into `dst`."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT, check=True, capture_output=True,
    ).stdout.decode()  # fmt: skip
    for rel in filter(None, out.split("\0")):
        src = ROOT / rel
        if not src.is_file():  # deleted but still tracked
            continue
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)
    for name in MAPPED:  # colonypick.<name> is the copy's <name>/ (see the module docstring)
        link = dst / "colonypick" / name
        if not link.exists():
            link.symlink_to(Path("..") / name)


def test_env(copy: Path) -> dict[str, str]:
    """The environment of every test command: the copy first on the path, its own firmware."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(copy), env.get("PYTHONPATH"))))
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # a mutant's .pyc must never outlive it
    env["COLONYPICK_FIRMWARE_DIR"] = str(copy / "firmware")
    return env


def run(cmd: list[str], cwd: Path, timeout_s: float) -> tuple[int | None, str]:
    """Run `cmd` in its own process group; (exit status or None on a timeout, output's tail).

    The group is killed on a timeout, and by `kill_live` on Ctrl-C: a test that started an arm
    simulator or a service leaves nothing behind.
    """
    p = subprocess.Popen(cmd, cwd=cwd, env=test_env(cwd), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    with _live_lock:
        _live.add(p)
    if _stop.is_set():  # started while the run was being stopped
        _killpg(p)
    try:
        out, _ = p.communicate(timeout=timeout_s)
        return p.returncode, out[-3000:]
    except subprocess.TimeoutExpired:
        _killpg(p)
        p.communicate()
        return None, "timeout"
    finally:
        with _live_lock:
            _live.discard(p)


def _killpg(p: subprocess.Popen[str]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(p.pid, signal.SIGKILL)


def _interrupted(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def kill_live() -> None:
    """Kill the process group of every test command still running."""
    with _live_lock:
        for p in list(_live):
            _killpg(p)


def check_copy_imports(copy: Path) -> None:
    """Refuse to go on unless the copy's tests import the copy's modules and firmware."""
    probe = ("import colonypick.services.arm.protocol as p, colonypick.secure as s\n"
             "from colonypick.services.arm import simavr\n"
             "print(p.__file__, s.__file__, simavr.firmware_dir(), sep='\\n')")
    rc, out = run([sys.executable, "-c", probe], copy, 60)
    paths = out.split()
    if rc != 0 or not all(Path(f).resolve().is_relative_to(copy.resolve()) for f in paths):
        raise SystemExit(f"the copy imports modules outside it: {out}")


def pytest_cmd(tests: tuple[str, ...]) -> list[str]:
    """The fast test command of a group or mutant: stop at the first failure.

    Without hypothesis's pytest plugin, whose import is half of pytest's start here (none of
    these tests uses it; a test that did would still run, without the plugin's options).
    """
    return [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
            "-p", "no:hypothesispytest", *tests]


def run_tests(copy: Path, tests: tuple[str, ...], timeout_s: float) -> tuple[bool, str]:
    """Run `tests` in the copy; (passed, the output's tail). A timeout counts as failed."""
    rc, out = run(pytest_cmd(tests), copy, timeout_s)
    return rc == 0, out


def check_tests(root: Path, name: str, tests: tuple[str, ...]) -> None:
    """Refuse tests whose file is not in the checkout (a missing file would pass for a kill)."""
    for t in tests:
        if not (root / t.split("::")[0]).is_file():
            raise SystemExit(f"{name}: no test file {t.split('::')[0]}")


def check_anchor(root: Path, m: Mutant) -> None:
    """Refuse a mutant whose `old` text is not exactly once in its file, or whose tests are gone."""
    n = (root / m.path).read_text().count(m.old)
    if n != 1:
        raise SystemExit(f"mutant {m.id}: its text occurs {n} times in {m.path} (not once)")
    check_tests(root, m.id, m.tests)


def line_of(text: str, old: str) -> int:
    """The 1-based line where `old` starts in `text`."""
    return text[: text.index(old)].count("\n") + 1


def build_firmware(copy: Path, name: str) -> None:
    """Build the copy's firmware and its simulator build as the tests do; refuse a failure."""
    fw = copy / "firmware"
    rc, out = run(["make", "-C", str(fw), f"BUILD={fw / 'build'}", "all", "sim"], copy, 300)
    if rc != 0:
        raise SystemExit(f"{name} does not build:\n{out}")


def run_mutants(copy: Path, mutants: tuple[Mutant, ...], part: str) -> list[dict[str, Any]]:
    """Apply each hand-written mutant in the copy, run its tests, restore the file.

    The tests of all of them run once unmutated first: a kill is a test that passed before.
    """
    if part == "firmware":
        build_firmware(copy, "the unmutated firmware")
    union = tuple(dict.fromkeys(t for m in mutants for t in m.tests))
    passed, tail = run_tests(copy, union, max(m.timeout_s for m in mutants) * 3)
    if not passed:
        raise SystemExit(f"{part}: the mutants' tests fail unmutated:\n{tail}")
    results = []
    for m in mutants:
        if _stop.is_set():
            break
        path = copy / m.path
        original = path.read_text()
        path.write_text(original.replace(m.old, m.new, 1))
        t0 = time.monotonic()
        try:
            if m.path.endswith(".c"):
                build_firmware(copy, f"mutant {m.id}")  # one that does not build: a broken list
            passed, _tail = run_tests(copy, m.tests, m.timeout_s)
        finally:
            path.write_text(original)
        res: dict[str, Any] = {
            "part": part, "id": m.id, "file": m.path, "line": line_of(original, m.old),
            "what": m.what, "killed": not passed, "seconds": round(time.monotonic() - t0, 1),
        }  # fmt: skip
        log(f"{part} {m.id}: {'killed' if not passed else 'SURVIVED'} ({res['seconds']} s)")
        results.append(res)
    return results


def annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """((line, col), (end line, end col)) of every annotation in `source` (1-based lines)."""
    spans = []
    for node in ast.walk(ast.parse(source)):
        ann: list[ast.expr | None] = []
        if isinstance(node, ast.arg | ast.AnnAssign):
            ann = [node.annotation]
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            ann = [node.returns]
        for a in ann:
            if a is not None and a.end_lineno is not None and a.end_col_offset is not None:
                spans.append(((a.lineno, a.col_offset), (a.end_lineno, a.end_col_offset)))
    return spans


def tool_session(copy: Path, work: Path, g: Group) -> tuple[Path, list[Any]]:
    """cosmic-ray's session (its SQLite work db) of a group, and the work items to run.

    Every mutation cosmic-ray's operators make of the module goes into the session; those outside
    the group's functions or `OPERATORS` are recorded there as skipped.
    """
    from cosmic_ray.commands.init import init
    from cosmic_ray.work_db import use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    session = work / f"{g.name}-{copy.name}.sqlite"
    spans = annotation_spans((copy / g.module).read_text())
    with use_db(str(session)) as db:
        init([copy / g.module], db, {})
        todo, skip = [], []
        for w in db.work_items:
            m = w.mutations[0]
            inside = g.functions is None or m.definition_name in g.functions
            # `X | None` in a signature: annotations are never evaluated (postponed evaluation,
            # every module has `from __future__ import annotations`), an equivalent mutant
            annotation = any(a <= tuple(m.start_pos) < b for a, b in spans)
            ok = inside and OPERATORS.match(m.operator_name) and not annotation
            (todo if ok else skip).append(w)
        db.set_multiple_results([w.job_id for w in skip],
                                WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
    return session, todo


def run_group(copy: Path, work: Path, g: Group) -> list[dict[str, Any]]:
    """cosmic-ray over one group: each mutation applied in the copy, the group's tests run."""
    import cosmic_ray.plugins
    from cosmic_ray.mutating import use_mutation
    from cosmic_ray.work_db import use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

    passed, tail = run_tests(copy, g.tests, g.timeout_s)
    if not passed:
        raise SystemExit(f"group {g.name}: its tests fail unmutated:\n{tail}")
    session, todo = tool_session(copy, work, g)
    log(f"tool {g.name}: {len(todo)} mutants of {g.module} "
        f"({'all of it' if g.functions is None else ', '.join(g.functions)})")
    t0 = time.monotonic()
    results = []
    with use_db(str(session)) as db:
        for w in todo:
            if _stop.is_set():
                break
            m = w.mutations[0]
            op = cosmic_ray.plugins.get_operator(m.operator_name)(**(m.operator_args or {}))
            with use_mutation(m.module_path, op, m.occurrence) as (before, after):
                if after is None:
                    db.set_result(w.job_id, WorkResult(worker_outcome=WorkerOutcome.NO_TEST))
                    continue
                passed, tail = run_tests(copy, g.tests, g.timeout_s)
            what = _changed(before, after, m.start_pos[0])
            db.set_result(w.job_id, WorkResult(
                worker_outcome=WorkerOutcome.NORMAL, output=tail, diff=what,
                test_outcome=TestOutcome.SURVIVED if passed else TestOutcome.KILLED,
            ))  # fmt: skip
            results.append({
                "part": "tool", "id": f"{g.name}:{m.operator_name}:{m.occurrence}",
                "file": g.module, "line": m.start_pos[0], "function": m.definition_name,
                "what": f"{m.definition_name}: {what} ({m.operator_name.split('/')[-1]})",
                "killed": not passed,
            })  # fmt: skip
    k = sum(r["killed"] for r in results)
    log(f"tool {g.name}: {k}/{len(results)} killed ({time.monotonic() - t0:.0f} s)")
    return results


def _changed(before: str, after: str, line: int) -> str:
    """`old -> new` of the mutated line (1-based `line`), stripped."""
    a, b = before.splitlines(), after.splitlines()
    old = a[line - 1].strip() if line <= len(a) else ""
    new = b[line - 1].strip() if line <= len(b) else ""
    return f"{old} -> {new}"


def summary(results: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """The JSON summary: totals, per part, and every survivor."""
    def count(rs: list[dict[str, Any]]) -> dict[str, int]:
        return {"total": len(rs), "killed": sum(r["killed"] for r in rs)}

    survived = [{k: r[k] for k in ("part", "file", "line", "what", "id")}
                for r in results if not r["killed"]]
    return {**count(results), "survived": survived,
            "parts": {p: count([r for r in results if r["part"] == p]) for p in PARTS},
            "seconds": round(seconds)}


def main(argv: list[str] | None = None) -> int:
    """Run the parts asked for; print progress on stderr and the JSON summary last on stdout."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--only", default=",".join(PARTS),
                    help=f"comma-separated parts to run ({', '.join(PARTS)})")
    ap.add_argument("--group", action="append", default=[],
                    help="tool part: only this group (repeatable)")
    ap.add_argument("--jobs", type=int, default=2, help="groups run at once, one copy each")
    ap.add_argument("--list", action="store_true", help="list the named and firmware mutants")
    args = ap.parse_args(argv)
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    if set(parts) - set(PARTS) or args.jobs < 1:
        ap.error(f"unknown part(s) {sorted(set(parts) - set(PARTS))} or --jobs < 1")
    for mut in (*NAMED, *FIRMWARE):
        check_anchor(ROOT, mut)
    for g in GROUPS:
        check_tests(ROOT, g.name, g.tests)
    if args.list:
        for mut in (*NAMED, *FIRMWARE):
            where = f"{mut.path}:{line_of((ROOT / mut.path).read_text(), mut.old)}"
            print(f"{mut.id}\t{where}\t{mut.what}")
        return 0
    jobs: list[tuple[str, Callable[[Path, Path], list[dict[str, Any]]]]] = []
    if "firmware" in parts:
        jobs.append(("firmware", lambda c, w: run_mutants(c, FIRMWARE, "firmware")))
    if "tool" in parts:
        for g in GROUPS:
            if not args.group or g.name in args.group:
                jobs.append((g.name, lambda c, w, g=g: run_group(c, w, g)))
    if "named" in parts:
        jobs.append(("named", lambda c, w: run_mutants(c, NAMED, "named")))
    for sig in (signal.SIGINT, signal.SIGTERM):  # a kill cleans up as Ctrl-C does (even where
        signal.signal(sig, _interrupted)  # a background job was started with SIGINT ignored)
    t0 = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="colonypick-mutants-"))
    results: list[dict[str, Any]] = []
    try:
        work = tmp / "work"
        work.mkdir()
        slots: queue.Queue[Path] = queue.Queue()
        for i in range(min(args.jobs, len(jobs))):
            copy = tmp / f"tree{i}"
            make_copy(copy)
            check_copy_imports(copy)
            slots.put(copy)
        log(f"{len(jobs)} jobs in {slots.qsize()} copies of the checkout under {tmp}")

        def job(fn: Callable[[Path, Path], list[dict[str, Any]]]) -> list[dict[str, Any]]:
            copy = slots.get()
            try:
                return fn(copy, work)
            finally:
                slots.put(copy)

        with ThreadPoolExecutor(max_workers=slots.qsize()) as ex:
            futures = [ex.submit(job, fn) for _name, fn in jobs]
            try:
                # short waits: the main thread must run to take Ctrl-C (a blocked wait never does)
                while not all(f.done() for f in futures):
                    wait(futures, timeout=0.5, return_when=FIRST_EXCEPTION)
                    for f in futures:
                        if f.done() and f.exception() is not None:
                            raise f.exception()  # type: ignore[misc]
                for f in futures:
                    results += f.result()
            except BaseException:
                _stop.set()
                for f in futures:
                    f.cancel()
                kill_live()
                raise
    finally:
        _stop.set()
        kill_live()
        shutil.rmtree(tmp, ignore_errors=True)
    out = summary(results, time.monotonic() - t0)
    for s in out["survived"]:
        log(f"survivor: {s['file']}:{s['line']} {s['what']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt as exc:
        log(f"interrupted ({exc or 'Ctrl-C'}): the copies are removed, the checkout is untouched")
        sys.exit(130)
