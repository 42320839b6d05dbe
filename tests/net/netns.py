"""Network namespaces, veth pairs and processes inside them, for the partition tests.

A `Topology` is a hub of namespaces around the router's: `<tag>-r` holds the router, and each
other namespace (`<tag>-v` for vision, `<tag>-s` for camera, ik and arm, `<tag>-o` for the
orchestrator) has one veth pair to it, on its own private /30 (10.213.1.0/30, .4/30, ...).
Traffic goes only between those addresses and each namespace's loopback. Everything is named with
a tag unique to the test run and removed by name in `close` (processes first, by their pids).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

ROUTER_PORT = 7447


class NetnsUnavailable(RuntimeError):
    """The kernel or the user refuses network namespaces (not root, no CAP_NET_ADMIN, no ip)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def netns_refusal() -> str | None:
    """Why network namespaces cannot be used here, or None when they can."""
    if sys.platform != "linux":
        return f"network namespaces are Linux only (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs these as root)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    name = f"cpk-probe-{secrets.token_hex(3)}"
    proc = _ip("netns", "add", name, check=False)
    if proc.returncode != 0:
        return f"`ip netns add` fails here: {proc.stderr.strip()}"
    _ip("netns", "delete", name, check=False)
    return None


def qdisc_refusal(kind: str, *args: str) -> str | None:
    """Why `tc qdisc add ... KIND ARGS` fails on a veth here (e.g. no sch_netem), or None."""
    if shutil.which("tc") is None:
        return "the `tc` command (iproute2) is not installed"
    tag = secrets.token_hex(3)
    ns = f"cpk-probe-{tag}"
    _ip("netns", "add", ns)
    try:
        _ip("-n", ns, "link", "add", f"q{tag}a", "type", "veth", "peer", "name", f"q{tag}b")
        proc = subprocess.run(
            ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", f"q{tag}a", "root", kind,
             *args],
            capture_output=True, text=True, timeout=20,
        )  # fmt: skip
        if proc.returncode != 0:
            return f"the kernel has no `{kind}` qdisc: {proc.stderr.strip()}"
        return None
    finally:
        _ip("netns", "delete", ns, check=False)


@dataclass
class Link:
    """One veth pair between the router's namespace and another.

    Attributes:
        ns: the other namespace; `dev` its end, `addr` its address.
        router_dev: the end in the router's namespace; `router_addr` its address.
    """

    ns: str
    dev: str
    addr: str
    router_dev: str
    router_addr: str

    @property
    def endpoint(self) -> str:
        """The router's Zenoh endpoint as seen from `ns`."""
        return f"tcp/{self.router_addr}:{ROUTER_PORT}"


@dataclass
class Proc:
    """A process started in a namespace, with its log file."""

    name: str
    ns: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log: IO[str]


@dataclass
class Topology:
    """The router's namespace and one namespace per other side, each linked to it by a veth pair.

    Args:
        sides: short names of the other namespaces (one letter each: "v", "s", "o").
        workdir: where the processes' logs go.
    """

    sides: Sequence[str]
    workdir: Path
    tag: str = field(default_factory=lambda: f"cpk{secrets.token_hex(3)}")
    links: dict[str, Link] = field(default_factory=dict)
    procs: list[Proc] = field(default_factory=list)
    _made: list[str] = field(default_factory=list)

    def ns(self, side: str) -> str:
        """The namespace name of `side` ("r" is the router's)."""
        return f"{self.tag}-{side}"

    def build(self) -> Topology:
        """Make the namespaces (loopback up) and the veth pairs with their addresses."""
        for side in ("r", *self.sides):
            name = self.ns(side)
            _ip("netns", "add", name)
            self._made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        router = self.ns("r")
        for k, side in enumerate(self.sides):
            base = 4 * k  # 10.213.1.<base>/30: .base+1 the router's end, .base+2 the side's
            link = Link(
                ns=self.ns(side),
                dev=f"{self.tag}{side}",
                addr=f"10.213.1.{base + 2}",
                router_dev=f"{self.tag}r{side}",
                router_addr=f"10.213.1.{base + 1}",
            )
            _ip("-n", router, "link", "add", link.router_dev, "type", "veth", "peer", "name",
                link.dev, "netns", link.ns)  # fmt: skip
            _ip("-n", router, "addr", "add", f"{link.router_addr}/30", "dev", link.router_dev)
            _ip("-n", link.ns, "addr", "add", f"{link.addr}/30", "dev", link.dev)
            _ip("-n", router, "link", "set", link.router_dev, "up")
            _ip("-n", link.ns, "link", "set", link.dev, "up")
            self.links[side] = link
        return self

    # links ----------------------------------------------------------------------------------------

    def cut(self, side: str) -> None:
        """Take `side`'s link down at both ends (as a pulled cable)."""
        link = self.links[side]
        _ip("-n", link.ns, "link", "set", link.dev, "down")
        _ip("-n", self.ns("r"), "link", "set", link.router_dev, "down")

    def mend(self, side: str) -> None:
        """Bring `side`'s link back up (its addresses come back with it)."""
        link = self.links[side]
        _ip("-n", self.ns("r"), "link", "set", link.router_dev, "up")
        _ip("-n", link.ns, "link", "set", link.dev, "up")

    def qdisc(self, side: str, kind: str, *args: str, both_ends: bool = False) -> None:
        """`tc qdisc add ... root KIND ARGS` on the router's end of `side`'s link.

        It shapes what the router sends toward `side`; `both_ends` shapes `side`'s replies too.
        """
        link = self.links[side]
        ends = [(self.ns("r"), link.router_dev)] + ([(link.ns, link.dev)] if both_ends else [])
        for ns, dev in ends:
            proc = subprocess.run(
                ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", kind, *args],
                capture_output=True, text=True, timeout=20,
            )  # fmt: skip
            if proc.returncode != 0:
                raise RuntimeError(f"tc qdisc add {kind} {' '.join(args)}: {proc.stderr.strip()}")

    # processes ------------------------------------------------------------------------------------

    def start(self, name: str, side: str, argv: Sequence[str], cwd: Path) -> Proc:
        """Start `argv` in `side`'s namespace (its own process group), output to `<name>.log`."""
        log_path = self.workdir / f"{name}.log"
        log = open(log_path, "w")  # noqa: SIM115 - closed in `close`
        env = {**os.environ, "PYTHONPATH": str(cwd), "PYTHONUNBUFFERED": "1"}
        popen = subprocess.Popen(
            ["ip", "netns", "exec", self.ns(side), *argv],
            cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True,
        )  # fmt: skip
        proc = Proc(name, self.ns(side), popen, log_path, log)
        self.procs.append(proc)
        return proc

    def logs(self, tail: int = 4000) -> str:
        """The end of every process's log, for an assertion message."""
        out = []
        for p in self.procs:
            if not p.log.closed:
                p.log.flush()
            text = p.log_path.read_text(errors="replace") if p.log_path.exists() else ""
            out.append(f"--- {p.name} (rc {p.popen.poll()}) ---\n{text[-tail:]}")
        return "\n".join(out)

    def close(self) -> None:
        """Stop every process (SIGTERM, then SIGKILL), then delete this topology's namespaces."""
        for p in reversed(self.procs):
            if p.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.popen.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in reversed(self.procs):
            try:
                p.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.popen.pid, signal.SIGKILL)
                p.popen.wait(timeout=10)
            p.log.close()
        for name in reversed(self._made):
            _ip("netns", "delete", name, check=False)
        self._made.clear()
