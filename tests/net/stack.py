"""The simulated station spread over network namespaces, as on two machines, and its observer.

`NetStack` starts, each in its own namespace of a `Topology`: the router (`<tag>-r`), vision
(`<tag>-v`), camera, ik and arm with the sim backends (`<tag>-s`: the firmware in simavr, the
rendered camera) and the orchestrator (`<tag>-o`, so that its link alone can be cut). Every
process gets the same station YAML, written as `colonypick up --sim` / `colonypick demo` write
theirs (`colonypick.stack.demo.station_config`): the camera renders the same scene file, the
orchestrator knows its plate centre, agar height and destination. The `Observer` runs in the
router's namespace, on its loopback, so it sees the orchestrator's events and status whichever
link is cut.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from colonypick.stack.demo import station_config
from colonypick.stack.supervisor import colonypick_argv
from tests.net.netns import ROUTER_PORT, Topology

REPO = Path(__file__).resolve().parents[2]

# Zenoh's lease (how long a silent link lives) is 10 s by default; 3 s lets a cut show sooner.
ZENOH_JSON5 = "{transport: {link: {tx: {lease: 3000, keep_alive: 4}}}}\n"


def small_scene(tmp: Path, n: int) -> Path:
    """The default scene with only `n` well-isolated colonies and no marker ink on the lid."""
    from colonypick.sim.scene import load_scene, save_scene

    scene = load_scene()
    keep = set(scene.isolated(4e-3)[:n])
    plate = scene.plate.model_copy(update={"marker": 0})
    small = scene.model_copy(
        update={"plate": plate, "colonies": [c for c in scene.colonies if c.id in keep]}
    )
    path = tmp / "scene.yaml"
    save_scene(small, path)
    return path


class Observer:
    """`tests/net/observer.py` in the router's namespace; its JSON lines, kept in order."""

    def __init__(self, topo: Topology) -> None:
        argv = [sys.executable, str(Path(__file__).with_name("observer.py")),
                "--connect", f"tcp/127.0.0.1:{ROUTER_PORT}"]  # fmt: skip
        self.proc = subprocess.Popen(
            ["ip", "netns", "exec", topo.ns("r"), *argv],
            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            stderr=open(topo.workdir / "observer.log", "w"),  # noqa: SIM115
            env={**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        self.lines: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue
            with self._cond:
                self.lines.append(obj)
                self._cond.notify_all()

    def send(self, command: str) -> None:
        """One command line to the observer (`run {...}`, `abort`)."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def wait(
        self, pred: Callable[[dict[str, Any]], bool], timeout_s: float, since: int = 0
    ) -> tuple[int, dict[str, Any]]:
        """The first line from index `since` on for which `pred` holds, and its index.

        Raises AssertionError after `timeout_s` (a generous bound: nothing is timed by it).
        """
        end = time.monotonic() + timeout_s
        i = since
        with self._cond:
            while True:
                while i < len(self.lines):
                    if pred(self.lines[i]):
                        return i, self.lines[i]
                    i += 1
                left = end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"not seen within {timeout_s:.0f} s")
                self._cond.wait(timeout=min(left, 1.0))

    def mark(self) -> int:
        """The index of the next line."""
        with self._cond:
            return len(self.lines)

    def events(self, since: int = 0) -> list[dict[str, Any]]:
        """The events seen from index `since` on."""
        with self._cond:
            return [ln["event"] for ln in self.lines[since:] if ln.get("kind") == "event"]

    def close(self) -> None:
        """Stop the observer."""
        if self.proc.poll() is None:
            try:
                self.send("quit")
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=5)


def is_event(name: str, **details: Any) -> Callable[[dict[str, Any]], bool]:
    """A predicate for `Observer.wait`: event `name` with these details."""

    def pred(line: dict[str, Any]) -> bool:
        if line.get("kind") != "event" or line["event"]["event"] != name:
            return False
        d = line["event"]["details"]
        return all(d.get(k) == v for k, v in details.items())

    return pred


def is_status(pred: Callable[[dict[str, Any]], bool]) -> Callable[[dict[str, Any]], bool]:
    """A predicate for `Observer.wait`: a status line for which `pred(status)` holds."""
    return lambda ln: ln.get("kind") == "status" and ln["status"] is not None and pred(ln["status"])


class NetStack:
    """The station over four namespaces (see the module docstring).

    Args:
        workdir: the test's folder (config, scene, journal, runs, logs).
        colonies: isolated colonies of the scene.
        orchestrator: extra orchestrator settings (timeouts).
    """

    def __init__(self, workdir: Path, colonies: int, orchestrator: dict[str, Any]) -> None:
        from colonypick.sim.scene import load_scene

        self.workdir = workdir
        self.scene_path = small_scene(workdir, colonies)
        self.scene = load_scene(self.scene_path)
        zcfg = workdir / "zenoh.json5"
        zcfg.write_text(ZENOH_JSON5)
        cfg = station_config(self.scene, str(self.scene_path), workdir, str(workdir / "runs"))
        cfg["orchestrator"].update(orchestrator)
        cfg["bus"] = {"station": "local", "zenoh_config": str(zcfg)}
        self.cfg = cfg
        self.cfg_path = workdir / "station.yaml"
        self.cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        self.journal_path = Path(cfg["orchestrator"]["journal_path"])
        self.topo = Topology(sides=("v", "s", "o"), workdir=workdir)
        self.observer: Observer | None = None

    def start(self) -> NetStack:
        """Build the namespaces, start every process and wait until all five services are up."""
        topo = self.topo.build()
        listen = [f"tcp/127.0.0.1:{ROUTER_PORT}"] + [ln.endpoint for ln in topo.links.values()]
        router = colonypick_argv("router", "--zenoh-config", str(self.workdir / "zenoh.json5"))
        for ep in listen:
            router += ["--listen", ep]
        topo.start("router", "r", router, REPO)
        self._wait_port()
        placement = {"vision": "v", "camera": "s", "ik": "s", "arm": "s", "orchestrator": "o"}
        for name, side in placement.items():
            argv = ["serve", name, "--connect", topo.links[side].endpoint,
                    "--config", str(self.cfg_path)]  # fmt: skip
            if name in ("camera", "arm"):
                argv.append("--sim")
            topo.start(name, side, colonypick_argv(*argv), self.workdir)
        self.observer = Observer(topo)
        self.observer.wait(lambda ln: ln.get("kind") == "ready", 60)
        self.observer.wait(
            is_status(lambda s: not s["missing_services"]), 240
        )  # every needed service has its liveliness token, as the orchestrator sees it
        return self

    def wait_log(self, name: str, texts: Sequence[str], timeout_s: float, since: int = 0) -> int:
        """Block until process `name`'s log holds one of `texts` past offset `since`.

        What a process saw while it was cut off; returns the log's length then.
        """
        (proc,) = [p for p in self.topo.procs if p.name == name]
        end = time.monotonic() + timeout_s
        while True:
            text = proc.log_path.read_text(errors="replace")
            if any(t in text[since:] for t in texts):
                return len(text)
            if time.monotonic() > end:
                raise AssertionError(f"{name} never logged any of {texts} in {timeout_s:.0f} s")
            time.sleep(0.2)

    def log_size(self, name: str) -> int:
        """The length of process `name`'s log now."""
        (proc,) = [p for p in self.topo.procs if p.name == name]
        return len(proc.log_path.read_text(errors="replace"))

    def _wait_port(self) -> None:
        end = time.monotonic() + 30
        probe = ["ip", "netns", "exec", self.topo.ns("r"), sys.executable, "-c",
                 "import socket,sys; socket.create_connection(('127.0.0.1', int(sys.argv[1])), 1)",
                 str(ROUTER_PORT)]  # fmt: skip
        while subprocess.run(probe, capture_output=True).returncode != 0:
            if time.monotonic() > end:
                raise RuntimeError("the router did not listen:\n" + self.topo.logs())
            time.sleep(0.3)

    def close(self) -> None:
        """Stop the observer, every process, and remove the namespaces."""
        try:
            if self.observer is not None:
                self.observer.close()
        finally:
            self.topo.close()
