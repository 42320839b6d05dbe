"""`colonypick up`: the router and every service as child processes of one supervisor.

The local equivalent of compose: each child runs in its own process group (so a service's own
children, such as the simavr firmware of the simulated arm, are signalled with it), its stdout and
stderr are merged and copied line by line with a `name |` prefix, a child that dies is restarted
with exponential backoff (reset once it has lived `stable_s`), and `stop()` (or SIGINT/SIGTERM in
`run_until_signal`) stops every child in reverse start order: SIGTERM, then SIGKILL after a grace
period. On Linux a child also receives SIGKILL if the supervisor itself dies, so nothing is left
behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from colonypick.schemas.keys import SERVICES
from colonypick.services.common.exitcodes import ExitCode

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except OSError:
        pass


def colonypick_argv(*args: str) -> list[str]:
    """Command line that runs the `colonypick` CLI with this interpreter (installed or not)."""
    return [sys.executable, "-m", "colonypick.cli", *args]


@dataclass
class ChildSpec:
    """One child process.

    Attributes:
        name: short name used as the log prefix (router, camera, ...).
        argv: the command line.
        env: extra environment variables (added to the supervisor's).
        ready_tcp: ("host", port) that accepts connections once the child is up; children after
            it in the list start only then (the router before the services).
        restart: restart the child when it exits.
    """

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    ready_tcp: tuple[str, int] | None = None
    restart: bool = True


@dataclass
class _Child:
    spec: ChildSpec
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.0
    next_start: float | None = None
    pump: threading.Thread | None = None
    exits: list[int] = field(default_factory=list)


def tcp_ready(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections at host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_taken(port: int, host: str = "127.0.0.1") -> bool:
    """Something listens on `host:port` already (a bind as the router's would fail)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a router binds
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


class Supervisor:
    """Starts, watches, restarts and stops a list of child processes.

    Args:
        specs: the children, in start order.
        out: where prefixed child output goes (default: stdout).
        backoff_initial_s: wait before the first restart [s]; doubles on each quick death.
        backoff_max_s: the longest wait between restarts [s].
        stable_s: a child that lived this long gets its backoff reset [s].
        stop_grace_s: time between SIGTERM and SIGKILL when stopping [s].
        ready_timeout_s: how long to wait for a `ready_tcp` child [s].
        cwd: working directory of the children (the caller's by default, so that relative paths
                and `runs/` mean what they meant to the person who started the stack).
    """

    def __init__(
        self,
        specs: Sequence[ChildSpec],
        out: IO[str] | None = None,
        *,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
        stable_s: float = 10.0,
        stop_grace_s: float = 8.0,
        ready_timeout_s: float = 20.0,
        cwd: Path | None = None,
    ) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"child names must be unique: {names}")
        self._children = [_Child(spec=s) for s in specs]
        self._out = out if out is not None else sys.stdout
        self._out_lock = threading.Lock()
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.stable_s = stable_s
        self.stop_grace_s = stop_grace_s
        self.ready_timeout_s = ready_timeout_s
        self.cwd = cwd or Path.cwd()
        self._lock = threading.RLock()
        self._stopping = threading.Event()  # no more restarts
        self._monitor_done = threading.Event()
        self._monitor: threading.Thread | None = None
        self.on_exit: Callable[[str, int], None] | None = None

    # public ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start every child in order (waiting for `ready_tcp` ones) and the monitor thread."""
        for child in self._children:
            self._spawn(child)
            if child.spec.ready_tcp is not None:
                host, port = child.spec.ready_tcp
                deadline = time.monotonic() + self.ready_timeout_s
                while not tcp_ready(host, port):
                    if child.proc is not None and child.proc.poll() is not None:
                        raise RuntimeError(
                            f"{child.spec.name} exited with {child.proc.returncode} before ready"
                        )
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{child.spec.name} not ready on {host}:{port}")
                    time.sleep(0.05)
        self._monitor_done.clear()
        self._monitor = threading.Thread(target=self._watch, name="supervisor", daemon=True)
        self._monitor.start()

    def pid(self, name: str) -> int | None:
        """Pid of the running child `name`, or None while it is down."""
        child = self._child(name)
        with self._lock:
            if child.proc is None or child.proc.poll() is not None:
                return None
            return child.proc.pid

    def restarts(self, name: str) -> int:
        """How many times `name` was restarted."""
        return self._child(name).restarts

    def names(self) -> list[str]:
        """Children names in start order."""
        return [c.spec.name for c in self._children]

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """Send `sig` to the child `name` (its whole process group); returns the pid signalled."""
        pid = self.pid(name)
        if pid is None:
            raise RuntimeError(f"{name} is not running")
        os.killpg(pid, sig)
        return pid

    def wait_running(
        self, name: str, timeout_s: float = 30.0, other_than: int | None = None
    ) -> int:
        """Wait until `name` runs (with a pid other than `other_than`); returns its pid."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            pid = self.pid(name)
            if pid is not None and pid != other_than:
                return pid
            time.sleep(0.05)
        raise TimeoutError(f"{name} did not (re)start within {timeout_s} s")

    def stop(self) -> dict[str, int | None]:
        """Stop every child in reverse start order; returns each child's exit code."""
        self._stopping.set()
        codes: dict[str, int | None] = {}
        for child in reversed(self._children):
            codes[child.spec.name] = self._terminate(child)
        # The monitor thread outlives the children it restarted: their parent-death signal is
        # tied to the thread that started them.
        self._monitor_done.set()
        if self._monitor is not None:
            self._monitor.join(timeout=5)
        for child in self._children:
            if child.pump is not None:
                child.pump.join(timeout=2)
        return codes

    def run_until_signal(self, until: Callable[[], bool] | None = None) -> int:
        """Start, then block until SIGINT/SIGTERM (or `until()` is true); stop everything.

        Returns 0 on a clean stop. Must be called from the main thread.
        """
        got: list[int] = []

        def handler(signum: int, _frame: object) -> None:
            got.append(signum)
            self._stopping.set()

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            self.start()
            while not self._stopping.is_set() and not (until is not None and until()):
                time.sleep(0.1)
        finally:
            self.stop()
            for s, h in old.items():
                signal.signal(s, h)
        if got:
            logger.info("stopped on signal %d", got[0])
        return ExitCode.OK

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # internals ------------------------------------------------------------------------------------

    def _child(self, name: str) -> _Child:
        for c in self._children:
            if c.spec.name == name:
                return c
        raise KeyError(name)

    def _write(self, name: str, line: str) -> None:
        with self._out_lock:
            try:
                self._out.write(f"{name:>12} | {line}\n")
                self._out.flush()
            except ValueError:  # output closed while stopping
                pass

    def _spawn(self, child: _Child) -> None:
        env = os.environ.copy()
        env.update(child.spec.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        proc = subprocess.Popen(
            child.spec.argv,
            cwd=str(self.cwd),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
        with self._lock:
            child.proc = proc
            child.started_at = time.monotonic()
            child.next_start = None
        child.pump = threading.Thread(
            target=self._pump,
            args=(child.spec.name, proc),
            name=f"log:{child.spec.name}",
            daemon=True,
        )
        child.pump.start()
        self._write("supervisor", f"started {child.spec.name} (pid {proc.pid})")

    def _pump(self, name: str, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        for raw in iter(proc.stdout.readline, b""):
            self._write(name, raw.decode("utf-8", "replace").rstrip("\n"))
        proc.stdout.close()

    def _watch(self) -> None:
        while not self._monitor_done.is_set():
            now = time.monotonic()
            for child in self._children:
                with self._lock:
                    if self._stopping.is_set():
                        break
                    proc = child.proc
                    if proc is not None and proc.poll() is not None:
                        code = proc.returncode
                        child.exits.append(code)
                        child.proc = None
                        lived = now - child.started_at
                        if lived >= self.stable_s:
                            child.backoff_s = 0.0
                        child.backoff_s = (
                            self.backoff_initial_s
                            if child.backoff_s == 0.0
                            else min(child.backoff_s * 2, self.backoff_max_s)
                        )
                        self._write(
                            "supervisor",
                            f"{child.spec.name} exited with {code} after {lived:.1f} s"
                            + (
                                f"; restart in {child.backoff_s:.1f} s"
                                if child.spec.restart
                                else ""
                            ),
                        )
                        if self.on_exit is not None:
                            self.on_exit(child.spec.name, code)
                        if child.spec.restart:
                            child.next_start = now + child.backoff_s
                    if (
                        child.proc is None
                        and child.next_start is not None
                        and now >= child.next_start
                    ):
                        child.restarts += 1
                        self._spawn(child)
            time.sleep(0.05)

    def _terminate(self, child: _Child) -> int | None:
        with self._lock:
            proc = child.proc
            child.next_start = None
        if proc is None:
            return child.exits[-1] if child.exits else None
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=self.stop_grace_s)
            except subprocess.TimeoutExpired:
                self._write("supervisor", f"{child.spec.name} ignored SIGTERM; SIGKILL")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
        # The group may still hold grandchildren that outlived their parent.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        self._write("supervisor", f"stopped {child.spec.name} ({proc.returncode})")
        return proc.returncode


# The orchestrator starts last (it pauses until the services it calls are alive) and, as stop()
# goes in reverse, stops first; the others keep the order of `SERVICES`.
STACK_SERVICES: tuple[str, ...] = tuple(sorted(SERVICES, key=lambda name: name == "orchestrator"))
"""Every service of the stack, in start order."""


SIM_SERVICES: tuple[str, ...] = ("camera", "arm")
"""Services that take `--sim` (the rendered camera, the firmware in simavr)."""


def config_models() -> dict[str, type[Any]]:
    """The config model of each service `up` starts (its section of the station file)."""
    from colonypick.services.arm.config import ArmConfig
    from colonypick.services.camera.config import CameraConfig
    from colonypick.services.ik.config import IKConfig
    from colonypick.services.orchestrator.config import OrchestratorConfig
    from colonypick.services.vision.config import VisionConfig

    return {"camera": CameraConfig, "vision": VisionConfig, "ik": IKConfig, "arm": ArmConfig,
            "orchestrator": OrchestratorConfig}  # fmt: skip


def stack_specs(
    port: int,
    *,
    station: str = "local",
    config: str | None = None,
    sim: bool = False,
    services: Sequence[str] = STACK_SERVICES,
    env: dict[str, str] | None = None,
    secure: str | Path | None = None,
) -> list[ChildSpec]:
    """The router on 127.0.0.1:`port` and one `colonypick serve NAME` child per service.

    With `sim`, the camera and the arm get `--sim` (the sim renderer, the firmware in simavr).
    With `secure` (a folder of `colonypick secure init`), the router runs its `router.json5`
    (mTLS, access control) on `tls/127.0.0.1:port` and each service connects as its own
    identity, `DIR/<service>.json5`, to `tls/localhost:port` (the router's certificate names
    localhost); `secure_problem` says what such a folder lacks.
    """
    endpoint = f"tcp/127.0.0.1:{port}"
    router_args = ["router", "--listen", endpoint]
    connect = endpoint
    if secure is not None:
        d = Path(secure).resolve()
        router_args = ["router", "--zenoh-config", str(d / "router.json5"),
                       "--listen", f"tls/127.0.0.1:{port}"]
        connect = f"tls/localhost:{port}"
    env = dict(env or {})
    specs = [
        ChildSpec(
            name="router",
            argv=colonypick_argv(*router_args),
            env=env,
            ready_tcp=("127.0.0.1", port),
        )
    ]
    for name in services:
        args = ["serve", name, "--connect", connect, "--station", station]
        if secure is not None:
            args += ["--zenoh-config", str(Path(secure).resolve() / f"{name}.json5")]
        if config:
            args += ["--config", config]
        if sim and name in SIM_SERVICES:
            args.append("--sim")
        specs.append(ChildSpec(name=name, argv=colonypick_argv(*args), env=env))
    return specs


def secure_problem(
    secure: str | Path, services: Sequence[str], station: str = "local"
) -> str | None:
    """What the folder `secure` lacks to run `services` of `station` (None: nothing).

    Besides the files, each service's identity must belong to `station` (or to every station,
    `*`): the router would deny every key of another station's identity without a word.
    """
    from colonypick.secure import Manifest, SecureError

    d = Path(secure)
    missing = [p.name for p in (d / "router.json5", *(d / f"{n}.json5" for n in services))
               if not p.is_file()]
    if missing:
        return (f"{d} has no {', '.join(missing)}: make it with `colonypick secure init --dir {d}`"
                " (or add an identity with `colonypick secure issue NAME --dir DIR`)")
    try:
        manifest = Manifest.load(d)
    except SecureError as exc:
        return str(exc)
    wrong = [f"{n} ({manifest.station_of(n)})" for n in services
             if manifest.station_of(n) not in (station, "*")]
    if wrong:
        return (f"the identities {', '.join(wrong)} of {d} are not of station {station!r}: run "
                f"`colonypick up --station {manifest.station} --secure {d}`, or issue them with "
                f"`colonypick secure issue NAME --dir {d} --station {station} --force`")
    return None
