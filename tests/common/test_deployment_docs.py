"""The TLS and access-control configs of docs/deployment.md, run as written.

A CA and one certificate per service identity are made with openssl; `colonypick router` runs
the router file of the docs with the access-control section of the docs; services connect with
the client file of the docs through `bus.zenoh_config`. Then: the orchestrator may move the arm,
the vision service may not (its query is dropped by the router) but may stop it, and a client
without a certificate of the CA does not get in.
"""

from __future__ import annotations

import os
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from colonypick.services.common.bus import BusConfig, BusError, open_session
from tests.conftest import ROOT, colonypick_cmd, free_port, wait_for

DOCS = ROOT / "docs" / "deployment.md"
ARM_KEYS = ("colonypick/local/arm/move", "colonypick/local/arm/stop")


def _blocks() -> dict[str, str]:
    """The json5 code blocks of the docs, by the name in their first comment line."""
    out = {}
    for body in re.findall(r"```json5\n(.*?)```", DOCS.read_text(), re.S):
        lines = [ln.strip() for ln in body.splitlines()]
        name = lines[0].lstrip("/ ").split(" ")[0] if lines[0].startswith("//") else ""
        key = "acl" if lines[0].startswith("// in router.json5") else name
        out[key] = "\n".join(body.splitlines()[1:])
    return out


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _certs(d: Path, names: list[str]) -> None:
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem",
             "-out", "ca.pem", "-days", "2", "-subj", "/CN=colonypick-test-ca", cwd=d)
    ext = d / "ext.cnf"
    ext.write_text("basicConstraints=CA:FALSE\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for n in names:
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{n}-key.pem",
                 "-out", f"{n}.csr", "-subj", f"/CN={n}", cwd=d)
        _openssl("x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
                 "-CAcreateserial", "-out", f"{n}.pem", "-days", "2", "-extfile", str(ext),
                 cwd=d)


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """A router started from the docs' router file + ACL section; (cert dir, endpoint)."""
    d = tmp_path_factory.mktemp("certs")
    names = ["router", "orchestrator", "vision", "arm"]
    _certs(d, names)
    blocks = _blocks()
    router = blocks["router.json5"].replace("/certs/", f"{d}/")
    acl = blocks["acl"]
    assert router.rstrip().endswith("}")
    # the ACL section goes "in router.json5": inside its outer braces
    (d / "router.json5").write_text(router.rstrip()[:-1] + acl + "\n}\n")
    for n in names[1:]:
        client = blocks["zenoh-client.json5"].replace("/certs/", f"{d}/")
        (d / f"{n}.json5").write_text(client.replace("vision-key.pem", f"{n}-key.pem")
                                      .replace("vision.pem", f"{n}.pem"))
    endpoint = f"tls/localhost:{free_port()}"
    proc = subprocess.Popen(
        colonypick_cmd("router", "--zenoh-config", str(d / "router.json5"), "--listen",
                       endpoint.replace("localhost", "127.0.0.1")),
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening" in line, line + proc.stdout.read()
        yield d, endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _client(d: Path, endpoint: str, name: str) -> zenoh.Session:
    return open_session(BusConfig(connect=[endpoint], zenoh_config=str(d / f"{name}.json5")))


def _replies(session: zenoh.Session, key: str) -> list[str]:
    return [r.ok.payload.to_string() for r in session.get(key, timeout=2.0) if r.ok is not None]


def test_only_the_orchestrator_may_move_the_arm_and_anyone_may_stop_it(
        secured: tuple[Path, str]) -> None:
    d, endpoint = secured
    with _client(d, endpoint, "arm") as arm, _client(d, endpoint, "orchestrator") as orch, \
            _client(d, endpoint, "vision") as vision:
        qs = [arm.declare_queryable(k, lambda q: q.reply(q.key_expr, "ok")) for k in ARM_KEYS]
        # the declarations reach the router and the clients asynchronously: poll the answers
        assert wait_for(lambda: _replies(orch, ARM_KEYS[0]) == ["ok"], timeout=10)
        assert wait_for(lambda: _replies(vision, ARM_KEYS[1]) == ["ok"], timeout=10)  # arm/stop
        assert _replies(vision, ARM_KEYS[0]) == []  # dropped by the router's ACL
        for q in qs:
            q.undeclare()


def test_a_client_without_a_certificate_of_the_ca_does_not_get_in(
        secured: tuple[Path, str], tmp_path: Path) -> None:
    d, endpoint = secured
    other = tmp_path / "other"
    other.mkdir()
    _certs(other, ["orchestrator"])  # right name, wrong CA
    cfg = (d / "orchestrator.json5").read_text().replace(str(d), str(other))
    (other / "orchestrator.json5").write_text(cfg.replace(f"{other}/ca.pem", f"{d}/ca.pem"))
    with pytest.raises(BusError):
        open_session(BusConfig(connect=[endpoint], zenoh_config=str(other / "orchestrator.json5")))


def test_the_install_table_names_real_extras_and_the_torch_constraint() -> None:
    from importlib.metadata import metadata

    extras = set(metadata("colonypick").get_all("Provides-Extra") or [])
    assert {"ik", "vision", "all"} <= extras
    rows = [ln for ln in DOCS.read_text().splitlines()
            if ln.startswith("|") and "pip install" in ln]
    assert len(rows) == 4, rows  # base, the Jetson, the GPU box, all
    for row in rows:
        _role, named, size, command = (c.strip() for c in row.strip("|").split("|"))
        assert int(size) > 0, row
        asked = re.findall(r"\[([a-z,]+)\]", command)
        assert [set(a.split(",")) for a in asked] == (
            [set(named.strip("`").split(","))] if asked else []), row
        assert all(set(a.split(",")) <= extras for a in asked), row
        assert command.rstrip("`").endswith("-c constraints.txt"), row
    assert (ROOT / "constraints.txt").is_file()
