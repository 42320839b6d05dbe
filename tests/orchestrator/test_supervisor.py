"""The supervisor with tiny real child processes: prefixes, restarts with backoff, clean stop."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from colonypick.stack.supervisor import ChildSpec, Supervisor, free_port, tcp_ready

REPO = Path(__file__).resolve().parents[2]


class Capture(io.StringIO):
    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()

    def text(self) -> str:
        with self.lock:
            return self.getvalue()


def py(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


SLEEPER = py(
    """
    import os, time
    print("hello from", os.getpid(), flush=True)
    while True:
        time.sleep(0.1)
    """
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is not alive
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _pid_in(path: Path) -> bool:
    """`path` holds a whole pid (it is written by another process: it may exist empty)."""
    try:
        return path.read_text().strip().isdigit()
    except OSError:
        return False


def _wait_for(pred, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_it_prefixes_logs_and_restarts_a_killed_child() -> None:
    out = Capture()
    sup = Supervisor([ChildSpec("alpha", SLEEPER)], out=out, backoff_initial_s=0.2)
    with sup:
        pid1 = sup.wait_running("alpha")
        assert _wait_for(lambda: f"alpha | hello from {pid1}" in out.text())
        sup.kill("alpha")
        pid2 = sup.wait_running("alpha", other_than=pid1)
        assert pid2 != pid1 and sup.restarts("alpha") == 1
        assert _wait_for(lambda: f"alpha | hello from {pid2}" in out.text())
        assert not _alive(pid1)
    assert not _alive(pid2)
    assert "alpha exited with -9" in out.text()


def test_backoff_grows_for_a_child_that_keeps_dying() -> None:
    out = Capture()
    sup = Supervisor(
        [ChildSpec("crasher", py("import sys; sys.exit(3)"))],
        out=out,
        backoff_initial_s=0.1,
        backoff_max_s=0.4,
        stable_s=60,
    )
    with sup:
        assert _wait_for(lambda: sup.restarts("crasher") >= 4, timeout_s=15)
    text = out.text()
    assert "restart in 0.1 s" in text and "restart in 0.2 s" in text and "restart in 0.4 s" in text
    assert "restart in 0.8 s" not in text  # capped at backoff_max_s


def test_stop_reaches_grandchildren_and_kills_a_child_that_ignores_sigterm(tmp_path: Path) -> None:
    pidfile = tmp_path / "grandchild.pid"
    parent = py(
        f"""
        import signal, subprocess, sys, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        open({str(pidfile)!r}, "w").write(str(g.pid))
        while True:
            time.sleep(0.1)
        """
    )
    out = Capture()
    sup = Supervisor([ChildSpec("stubborn", parent)], out=out, stop_grace_s=0.5)
    sup.start()
    pid = sup.wait_running("stubborn")
    assert _wait_for(lambda: _pid_in(pidfile))  # written once the grandchild was started
    grandchild = int(pidfile.read_text())
    codes = sup.stop()
    assert codes["stubborn"] == -signal.SIGKILL
    assert "ignored SIGTERM; SIGKILL" in out.text()
    assert _wait_for(lambda: not _alive(pid) and not _alive(grandchild), 5)


def test_later_children_wait_for_the_ready_port() -> None:
    port = free_port()
    server = py(
        f"""
        import socket, time
        time.sleep(0.7)
        s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", {port})); s.listen()
        while True:
            c, _ = s.accept(); c.close()
        """
    )
    client = py(
        f"""
        import socket
        socket.create_connection(("127.0.0.1", {port}), timeout=1).close()
        print("connected", flush=True)
        import time; time.sleep(60)
        """
    )
    out = Capture()
    sup = Supervisor(
        [ChildSpec("router", server, ready_tcp=("127.0.0.1", port)), ChildSpec("svc", client)],
        out=out,
    )
    with sup:
        assert tcp_ready("127.0.0.1", port)
        assert _wait_for(lambda: "svc | connected" in out.text())
        assert sup.restarts("svc") == 0


def test_sigterm_to_the_supervisor_stops_every_child(tmp_path: Path) -> None:
    pidfile = tmp_path / "child.pid"
    script = textwrap.dedent(
        f"""
        import sys
        from colonypick.stack.supervisor import ChildSpec, Supervisor
        code = "import os,time; open({str(pidfile)!r},'w').write(str(os.getpid())); time.sleep(600)"
        child = [sys.executable, "-c", code]
        sys.exit(Supervisor([ChildSpec("c", child)]).run_until_signal())
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE)
    try:
        assert _wait_for(lambda: _pid_in(pidfile))  # the child runs (the handler is set first)
        child = int(pidfile.read_text())
        assert _alive(child)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        assert _wait_for(lambda: not _alive(child), 5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_duplicate_names_are_refused() -> None:
    with pytest.raises(ValueError, match="unique"):
        Supervisor([ChildSpec("a", SLEEPER), ChildSpec("a", SLEEPER)])


def test_a_restarted_child_is_still_stopped_gracefully() -> None:
    graceful = py(
        """
        import signal, sys, time
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(7))
        print("up", flush=True)
        while True:
            time.sleep(0.05)
        """
    )
    out = Capture()
    sup = Supervisor([ChildSpec("g", graceful)], out=out, backoff_initial_s=0.1)
    sup.start()
    try:
        pid = sup.wait_running("g")
        assert _wait_for(lambda: "g | up" in out.text())
        sup.kill("g")
        sup.wait_running("g", other_than=pid)  # restarted by the monitor thread
        assert _wait_for(lambda: out.text().count("g | up") == 2)
    finally:
        codes = sup.stop()
    assert codes["g"] == 7  # SIGTERM reached its handler, not a parent-death SIGKILL


def test_children_die_with_a_killed_supervisor(tmp_path: Path) -> None:
    pidfile = tmp_path / "child.pid"
    script = textwrap.dedent(
        f"""
        import sys
        from colonypick.stack.supervisor import ChildSpec, Supervisor
        code = "import os,time; open({str(pidfile)!r},'w').write(str(os.getpid())); time.sleep(600)"
        sys.exit(Supervisor([ChildSpec("c", [sys.executable, "-c", code])]).run_until_signal())
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.DEVNULL)
    try:
        assert _wait_for(lambda: _pid_in(pidfile))  # the child runs (the handler is set first)
        child = int(pidfile.read_text())
        proc.kill()
        proc.wait(timeout=10)
        assert _wait_for(lambda: not _alive(child), 5)  # nothing is left behind
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
