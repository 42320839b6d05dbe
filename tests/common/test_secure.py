"""`colonypick secure`: the files it writes, and what its router lets each identity do.

The network tests run a real `colonypick router` from the generated `router.json5` (mTLS on
loopback, access control with `default_permission: "deny"`), the real arm service with the
firmware in simavr, and client sessions that each show one identity's certificate. A denied
query is dropped by the router: the caller gets no reply at all, never an error to read.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import stat
import subprocess
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import zenoh

from colonypick import secure
from colonypick.schemas.arm import JointsReply, MoveReply, MoveRequest, StopRequest
from colonypick.schemas.common import Empty, ServiceInfo
from colonypick.schemas.endpoints import TABLE
from colonypick.schemas.keys import Keys
from colonypick.services.common.bus import (
    BusConfig,
    BusError,
    CallTimeout,
    NoReply,
    call,
    open_session,
)
from colonypick.services.common.exitcodes import ExitCode
from tests.conftest import ROOT, colonypick_cmd, free_port, run_cli, wait_for, wait_serving

KEYS = Keys("local")
LISTED = ("orchestrator", "camera", "vision", "ik", "arm", "operator", "view")
needs_simavr = pytest.mark.skipif(
    shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="needs gcc-avr, avr-libc and libsimavr-dev (the arm runs its firmware in simavr)",
)


# the files ----------------------------------------------------------------------------------------


def _config(path: Path) -> dict:
    return json.loads("\n".join(path.read_text().splitlines()[1:]))  # after the // comment


def test_init_writes_a_ca_a_key_pair_per_identity_and_the_configs(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    d = tmp_path / "lab"
    r = run_cli("secure", "init", "--dir", str(d), "--host", "jetson.lab", "--host", "10.0.0.2")
    assert r.returncode == 0, r.stderr
    ca = x509.load_pem_x509_certificate((d / "certs" / "ca.pem").read_bytes())
    for name in secure.DEFAULT_IDENTITIES:
        cert = x509.load_pem_x509_certificate((d / "certs" / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        cert.verify_directly_issued_by(ca)
        key = d / "certs" / f"{name}-key.pem"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, name
    assert stat.S_IMODE((d / "ca-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    router = x509.load_pem_x509_certificate((d / "certs" / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "router", "jetson.lab"} <= set(san.get_values_for_type(x509.DNSName))
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.2"}
    rc = _config(d / "router.json5")
    assert rc["access_control"]["enabled"] is True
    assert rc["access_control"]["default_permission"] == "deny"
    assert rc["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert rc["transport"]["link"]["tls"]["enable_mtls"] is True
    for name in LISTED:
        cc = _config(d / f"{name}.json5")
        assert cc["connect"]["endpoints"] == ["tls/jetson.lab:7447"]  # the first --host
        tls = cc["transport"]["link"]["tls"]
        assert tls["connect_certificate"] == str(d / "certs" / f"{name}.pem")
        assert tls["enable_mtls"] is True
    assert not (d / "router-client.json5").exists()


def test_init_refuses_to_replace_a_ca_unless_forced(tmp_path: Path) -> None:
    d = tmp_path / "lab"
    secure.init(d, ["orchestrator"])
    before = (d / "certs" / "ca.pem").read_bytes()
    r = run_cli("secure", "init", "--dir", str(d))
    assert r.returncode == 64 and "already has a CA" in r.stderr
    assert (d / "certs" / "ca.pem").read_bytes() == before
    secure.init(d, ["orchestrator"], force=True)
    assert (d / "certs" / "ca.pem").read_bytes() != before


def test_a_relative_dir_gives_absolute_paths_and_force_drops_the_old_identities(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    m = secure.init(Path("lab"), ["orchestrator"], hosts=["fe80::1"])
    assert m.connect == "tls/[fe80::1]:7447"
    secure.issue(Path("lab"), "dashboard")
    tls = _config(tmp_path / "lab" / "dashboard.json5")["transport"]["link"]["tls"]
    assert tls["connect_private_key"] == str(tmp_path / "lab" / "certs" / "dashboard-key.pem")
    secure.init(Path("lab"), ["view"], force=True)
    left = {p.name for p in (tmp_path / "lab").rglob("*") if p.is_file()}
    assert not {n for n in left if n.startswith(("dashboard", "orchestrator"))}, left
    assert {"view.json5", "view.pem", "router.json5"} <= left


@pytest.mark.parametrize("argv, says", [
    (["init", "--host", "bad host"], "invalid --host"),
    (["init", "--port", "70000"], "invalid port"),
    (["init", "--identities", "orchestrator,No"], "invalid identity name"),
])
def test_init_refuses_bad_input_and_writes_nothing(tmp_path: Path, argv: list[str], says: str
                                                   ) -> None:
    r = run_cli("secure", *argv, "--dir", str(tmp_path / "lab"))
    assert r.returncode == 64 and says in r.stderr, r.stderr
    assert not (tmp_path / "lab").exists()


@pytest.mark.parametrize("argv, says", [
    (["issue", "Bad Name"], "invalid identity name"),
    (["issue", "orchestrator"], "exists already"),
    (["issue", "x", "--role", "root"], "invalid choice"),
])
def test_issue_refuses_bad_input(tmp_path: Path, argv: list[str], says: str) -> None:
    secure.init(tmp_path, ["orchestrator"])
    r = run_cli("secure", *argv, "--dir", str(tmp_path))
    assert r.returncode == 64 and says in r.stderr, r.stderr


def test_issue_without_a_ca_says_to_run_init(tmp_path: Path) -> None:
    r = run_cli("secure", "issue", "dashboard", "--dir", str(tmp_path))
    assert r.returncode == 64 and "secure init" in r.stderr


def _subjects(d: Path) -> dict[str, list[str]]:
    ac = _config(d / "router.json5")["access_control"]
    return {s["id"]: s["cert_common_names"] for s in ac["subjects"]}


def test_issue_adds_a_name_that_gets_nothing_unless_given_a_role(tmp_path: Path) -> None:
    secure.init(tmp_path)
    secure.issue(tmp_path, "dashboard")
    secure.issue(tmp_path, "tablet", role="view")
    secure.issue(tmp_path, "vision2", role="vision")
    subjects = _subjects(tmp_path)
    names = {n for ns in subjects.values() for n in ns}
    assert "dashboard" not in names  # in no subject: the default, deny, is all it gets
    assert (tmp_path / "dashboard.json5").is_file()
    assert subjects["view@local"] == ["tablet", "view"]
    assert subjects["vision@local"] == ["vision", "vision2"]
    assert "router" not in names  # the router's own certificate is no client
    assert all(subjects.values())  # a subject without names must never be written


def test_every_identity_belongs_to_a_station_and_its_rules_name_only_that_station(
        tmp_path: Path) -> None:
    r = run_cli("secure", "init", "--dir", str(tmp_path), "--station", "b",
                "--identities", "orchestrator,ik,vision")
    assert r.returncode == 0, r.stderr
    assert run_cli("secure", "issue", "ik-local", "--role", "ik", "--station", "local",
                   "--dir", str(tmp_path)).returncode == 0
    assert run_cli("secure", "issue", "shared", "--role", "vision", "--station", "*",
                   "--dir", str(tmp_path)).returncode == 0
    assert run_cli("secure", "issue", "tablet", "--role", "view",
                   "--dir", str(tmp_path)).returncode == 0  # the init's station: b
    m = json.loads((tmp_path / "identities.json").read_text())
    assert m["station"] == "b"
    assert m["identities"]["ik-local"] == {"role": "ik", "station": "local"}
    assert m["identities"]["shared"] == {"role": "vision", "station": "*"}
    assert m["identities"]["tablet"] == {"role": "view", "station": "b"}
    secure.issue(tmp_path, "shared", force=True)  # a new key pair keeps its station
    assert secure.Manifest.load(tmp_path).station_of("shared") == "*"
    assert _subjects(tmp_path) == {"orchestrator@b": ["orchestrator"], "vision@*": ["shared"],
                                   "vision@b": ["vision"], "ik@b": ["ik"],
                                   "ik@local": ["ik-local"], "view@b": ["tablet"]}
    ac = _config(tmp_path / "router.json5")["access_control"]
    for role, station in (("ik", "b"), ("ik", "local"), ("vision", "*"), ("orchestrator", "b")):
        rules = _rules_of(ac, role, station)
        for r in rules:
            stations = {k.split("/")[1] for k in r["key_exprs"]}
            assert stations == ({"*"} if "alive/*" in r["key_exprs"][0] else {station}), r
    assert _keys(_rules_of(ac, "ik", "local"), "ingress", "declare_queryable", "b") == set()
    assert _keys(_rules_of(ac, "orchestrator", "b"), "ingress", "query", "local") == set()
    assert _keys(_rules_of(ac, "vision", "*"), "ingress", "declare_queryable", "*") == {
        "vision/segment", "vision/info"}


def test_an_identities_file_of_before_the_stations_is_read_as_local(tmp_path: Path) -> None:
    secure.init(tmp_path, ["orchestrator", "ik"])
    (tmp_path / "identities.json").write_text(json.dumps(  # the old form: name -> role
        {"identities": {"router": "router", "orchestrator": "orchestrator", "ik": "ik"},
         "hosts": [], "port": 7447}))
    m = secure.issue(tmp_path, "ik2", role="ik")
    assert m.station == "local" and m.station_of("ik") == m.station_of("ik2") == "local"
    assert _subjects(tmp_path)["ik@local"] == ["ik", "ik2"]
    saved = json.loads((tmp_path / "identities.json").read_text())
    assert saved["identities"]["orchestrator"] == {"role": "orchestrator", "station": "local"}


@pytest.mark.parametrize("argv", [["init", "--station", "B!"], ["issue", "x", "--station", "a/b"]])
def test_a_bad_station_is_refused(tmp_path: Path, argv: list[str]) -> None:
    if argv[0] == "issue":
        secure.init(tmp_path / "lab", ["orchestrator"])
    r = run_cli("secure", *argv, "--dir", str(tmp_path / "lab"))
    assert r.returncode == 64 and "invalid --station" in r.stderr, r.stderr
    if argv[0] == "issue":
        assert "x" not in secure.Manifest.load(tmp_path / "lab").identities
    else:
        assert not (tmp_path / "lab").exists()


def _rules_of(ac: dict, role: str, station: str = "local") -> list[dict]:
    (policy,) = [p for p in ac["policies"] if p["subjects"] == [f"{role}@{station}"]]
    return [r for r in ac["rules"] if r["id"] in policy["rules"]]


def _keys(rules: list[dict], flow: str, message: str, station: str | None = None) -> set[str]:
    """The paths of the rules' keys (`arm/move`); with `station`, only that station's keys."""
    out = set()
    for r in rules:
        if flow in r["flows"] and message in r["messages"]:
            for k in r["key_exprs"]:
                prefix, st, path = k.split("/", 2)
                assert prefix == "colonypick", k
                if station is None or st == station:
                    out.add(path)
    return out


def test_the_acl_comes_from_the_endpoint_table() -> None:
    ac = secure.acl({n: n for n in secure.ROLES})
    assert all(r["permission"] == "allow" for r in ac["rules"])  # deny is the default, alone
    paths = {e.path for e in TABLE} | {f"alive/{s}" for s in {e.service for e in TABLE}}
    for r in ac["rules"]:  # the station's own keys; only the liveliness of every station
        assert all(k.startswith("colonypick/local/") or re.fullmatch(r"colonypick/\*/alive/\*", k)
                   for k in r["key_exprs"]), r
        assert _keys([r], r["flows"][0], r["messages"][0]) <= paths | {"alive/*"}, r
    motion = set(secure.arm_motion())
    assert {"arm/move", "arm/syringe", "arm/home"} <= motion
    assert not motion & {"arm/stop", "arm/info"}
    for role in secure.ROLES[1:]:
        rules = _rules_of(ac, role)
        own = {e.path for e in TABLE if e.service == role}
        # each identity declares only its own service's keys
        assert _keys(rules, "ingress", "declare_queryable") == {
            e.path for e in TABLE if e.service == role and e.kind == "queryable"}
        assert _keys(rules, "ingress", "reply") <= own
        assert _keys(rules, "egress", "query") <= own  # only it is asked its keys
        assert _keys(rules, "ingress", "put") <= own
        assert _keys(rules, "ingress", "liveliness_token") <= {f"alive/{role}"}
        calls = _keys(rules, "ingress", "query")
        # every listed identity may stop the arm and read every info and the run's status
        assert {"arm/stop", "orchestrator/status"} <= calls
        assert {e.path for e in TABLE if e.name == "info"} <= calls
        assert bool(calls & motion) == (role in ("orchestrator", "operator")), role
    view = _keys(_rules_of(ac, "view"), "ingress", "query")
    # an explicit list: a new orchestrator endpoint (destinations: `retire`) is not view's
    assert {p for p in view if p.startswith("orchestrator/")} == {
        "orchestrator/run", "orchestrator/control", "orchestrator/status", "orchestrator/info"}
    assert "orchestrator/destinations" in _keys(_rules_of(ac, "operator"), "ingress", "query")
    assert _keys(_rules_of(ac, "view"), "ingress", "declare_subscriber") == {
        "camera/preview", "orchestrator/events"}
    orch = _keys(_rules_of(ac, "orchestrator"), "ingress", "query")
    assert {e.path for e in TABLE if e.kind == "queryable"
            and e.service in ("camera", "vision", "ik", "arm")} <= orch
    assert _keys(_rules_of(ac, "camera"), "ingress", "query") >= {"ik/fk"}
    assert _keys(_rules_of(ac, "camera"), "ingress", "declare_subscriber") == {"arm/state"}
    assert secure.acl({"dashboard": None})["subjects"] == []
    with pytest.raises(KeyError, match="arm/fly"):  # a hand-written grant the table lacks
        secure._in_table_order(["arm/fly"])


def test_a_new_endpoint_is_denied_until_granted(monkeypatch: pytest.MonkeyPatch) -> None:
    """A new arm endpoint is motion, a new orchestrator endpoint is not view's (fails closed)."""
    from colonypick.schemas.endpoints import Endpoint

    new = (Endpoint("arm", "fly", "queryable", Empty, Empty),
           Endpoint("orchestrator", "purge", "queryable", Empty, Empty))
    monkeypatch.setattr(secure, "TABLE", (*TABLE, *new))
    assert "arm/fly" in secure.arm_motion()
    ac = secure.acl({n: n for n in secure.ROLES})
    for role in ("view", "camera", "vision", "ik", "arm"):
        assert not _keys(_rules_of(ac, role), "ingress", "query") & {"arm/fly",
                                                                       "orchestrator/purge"}, role
    assert {"arm/fly", "orchestrator/purge"} <= _keys(_rules_of(ac, "operator"), "ingress",
                                                       "query")
    assert "arm/fly" in _keys(_rules_of(ac, "orchestrator"), "ingress", "query")
    assert "orchestrator/purge" in _keys(_rules_of(ac, "orchestrator"), "ingress",
                                         "declare_queryable")  # it serves it, as its own


# the network --------------------------------------------------------------------------------------


class Lab:
    """A `secure init` folder and its router on loopback.

    Beside the default identities of station `local`: `dashboard` (no role), `ik-b` and `orch-b`
    (the ik and orchestrator of station `b`), `vision-all` (a vision worker of every station),
    and `arm-p`, `camera-p`, `orchestrator-p`, `vision-p` of station `pubsub`.
    """

    def __init__(self, d: Path, endpoint: str) -> None:
        self.dir = d
        self.endpoint = endpoint

    def session(self, name: str) -> zenoh.Session:
        """A client session showing `name`'s certificate."""
        return open_session(BusConfig(connect=[self.endpoint],
                                      zenoh_config=str(self.dir / f"{name}.json5")))


def _start_router(d: Path, port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        colonypick_cmd("router", "--zenoh-config", str(d / "router.json5"),
                       "--listen", f"tls/127.0.0.1:{port}"),
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening" in line, line + proc.stdout.read()
    return proc


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """The lab's files made by the CLI, and `colonypick router` running their router.json5."""
    d = tmp_path_factory.mktemp("secure") / "lab"
    assert run_cli("secure", "init", "--dir", str(d)).returncode == 0
    assert run_cli("secure", "issue", "dashboard", "--dir", str(d)).returncode == 0
    pubsub = [(f"{role}-p", role, "pubsub") for role in ("arm", "camera", "orchestrator", "vision")]
    for name, role, station in (("ik-b", "ik", "b"), ("orch-b", "orchestrator", "b"),
                                ("vision-all", "vision", "*"), *pubsub):
        r = run_cli("secure", "issue", name, "--role", role, "--station", station, "--dir", str(d))
        assert r.returncode == 0, r.stderr
    port = free_port()
    proc = _start_router(d, port)
    try:
        yield Lab(d, f"tls/localhost:{port}")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture(scope="module")
def arm(lab: Lab) -> Iterator[subprocess.Popen[bytes]]:
    """The real arm service (firmware in simavr) connected as the `arm` identity."""
    if shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists():
        pytest.skip("needs gcc-avr, avr-libc and libsimavr-dev")
    proc = subprocess.Popen(
        colonypick_cmd("serve", "arm", "--sim", "--connect", lab.endpoint,
                       "--zenoh-config", str(lab.dir / "arm.json5")),
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with lab.session("orchestrator") as s:
            wait_serving(s, "local", "arm", timeout=180)
        yield proc
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)


def _move(s: zenoh.Session, base_yaw: float) -> MoveReply:
    return call(s, KEYS.arm_move, MoveRequest(joints={"base_yaw": base_yaw}, duration_s=0.3),
                MoveReply, timeout_s=20)


def _joints(s: zenoh.Session) -> dict[str, float]:
    return call(s, KEYS.arm_stop, StopRequest(), JointsReply, timeout_s=5).joints


def _replies(s: zenoh.Session, key: str, body: str = "{}") -> list[str]:
    """Every reply to one query (target ALL: every queryable the router lets it reach)."""
    return [(r.ok.payload.to_string() if r.ok is not None else "err")
            for r in s.get(key, payload=body, timeout=5.0, target=zenoh.QueryTarget.ALL)]


@needs_simavr
def test_the_orchestrator_and_the_operator_move_the_arm_no_one_else(lab: Lab, arm: object
                                                                      ) -> None:
    with lab.session("orchestrator") as orch:
        rep = _move(orch, 0.2)
        assert rep.accepted and abs((rep.reached or {})["base_yaw"] - 0.2) < 0.02
        for name in ("vision", "view", "camera", "ik", "dashboard"):
            with lab.session(name) as other:
                with pytest.raises((NoReply, CallTimeout)):  # dropped by the router: no answer
                    call(other, KEYS.arm_move, MoveRequest(joints={"base_yaw": -0.3}),
                         MoveReply, timeout_s=2)
                with pytest.raises((NoReply, CallTimeout)):
                    call(other, KEYS.arm_home, Empty(), JointsReply, timeout_s=2)
        assert abs(_joints(orch)["base_yaw"] - 0.2) < 0.02  # it never moved for them
    with lab.session("operator") as op:  # jogging, calibration
        assert abs((_move(op, -0.1).reached or {})["base_yaw"] + 0.1) < 0.02


@needs_simavr
def test_an_unlisted_identity_can_serve_no_arm_or_ik_key(lab: Lab, arm: object) -> None:
    asked: list[str] = []
    keys = [e for e in TABLE if e.kind == "queryable" and e.service in ("arm", "ik")]
    with lab.session("dashboard") as dash, lab.session("ik") as ik, \
            lab.session("orchestrator") as orch:
        impostors = [dash.declare_queryable(k, lambda q: (asked.append(str(q.key_expr)),
                                                          q.reply(q.key_expr, "impostor")))
                     for k in [KEYS.endpoint(e.service, e.name) for e in keys]
                     + ["colonypick/*/arm/move", "colonypick/**"]]
        real_ik = ik.declare_queryable(KEYS.ik_solve, lambda q: q.reply(q.key_expr, "ik"))
        wait_serving(orch, "local", "arm")
        assert wait_for(lambda: _replies(orch, KEYS.ik_solve) == ["ik"], timeout=10)
        time.sleep(0.5)  # the impostor's declarations had every chance to arrive
        body = MoveRequest(joints={"base_yaw": 0.05}, duration_s=0.2).model_dump_json()
        moves = _replies(orch, KEYS.arm_move, body)
        assert len(moves) == 1 and MoveReply.model_validate_json(moves[0]).accepted
        assert _replies(orch, KEYS.ik_solve) == ["ik"]
        for e in keys:  # only the real services answer, whatever key
            assert "impostor" not in _replies(orch, KEYS.endpoint(e.service, e.name)), e.path
        # the bus' own call gets the real reply too
        assert call(orch, KEYS.arm_info, Empty(), ServiceInfo).service == "arm"
        assert asked == []  # the router never passed a query to the impostor
        for q in [*impostors, real_ik]:
            q.undeclare()
    # and the unlisted identity asks nothing: not even stop, info or the live services
    with lab.session("dashboard") as dash:
        with pytest.raises((NoReply, CallTimeout)):
            call(dash, KEYS.arm_info, Empty(), ServiceInfo, 2)
        assert [r for r in dash.liveliness().get(KEYS.alive_all, timeout=1.0)
                if r.ok is not None] == []


def test_vision_cannot_serve_ik_solve(lab: Lab) -> None:
    asked: list[str] = []
    with lab.session("vision") as vision, lab.session("ik") as ik, \
            lab.session("orchestrator") as orch:
        fake = vision.declare_queryable(KEYS.ik_solve, lambda q: (asked.append("x"),
                                                                  q.reply(q.key_expr, "vision")))
        real = ik.declare_queryable(KEYS.ik_solve, lambda q: q.reply(q.key_expr, "ik"))
        assert wait_for(lambda: _replies(orch, KEYS.ik_solve) == ["ik"], timeout=10)
        real.undeclare()  # with the real one gone, nobody answers: vision still is not asked
        assert wait_for(lambda: _replies(orch, KEYS.ik_solve) == [], timeout=10)
        assert asked == []
        fake.undeclare()


def test_only_the_arm_publishes_its_state_and_no_one_fakes_a_liveliness_token(lab: Lab) -> None:
    keys = Keys("pubsub")  # a station of its own: the module's arm service holds local's tokens
    got: dict[str, list[str]] = {"camera": [], "orchestrator": [], "vision": []}
    alive: list[str] = []
    with lab.session("arm-p") as arm, lab.session("dashboard") as dash, \
            lab.session("vision-p") as vision, lab.session("camera-p") as cam, \
            lab.session("orchestrator-p") as orch:
        subs = [s.declare_subscriber(keys.arm_state, lambda x, n=n: got[n].append(
            x.payload.to_string())) for n, s in (("camera", cam), ("orchestrator", orch),
                                                   ("vision", vision))]
        watch = orch.liveliness().declare_subscriber(
            keys.alive_all, lambda x: alive.append(str(x.key_expr)), history=True)
        fakes = [dash.liveliness().declare_token(keys.alive("ik")),
                 vision.liveliness().declare_token(keys.alive("arm"))]
        time.sleep(1.0)
        assert alive == []  # vision's alive/arm and the dashboard's alive/ik never reach it
        real = arm.liveliness().declare_token(keys.alive("arm"))
        assert wait_for(lambda: alive == [keys.alive("arm")], timeout=10)
        pubs = {n: s.declare_publisher(keys.arm_state) for n, s in
                (("arm", arm), ("dashboard", dash), ("vision", vision))}

        def put_all() -> bool:
            for n, p in pubs.items():
                p.put(n)
            return bool(got["camera"]) and bool(got["orchestrator"])

        assert wait_for(put_all, timeout=10, interval=0.2)
        time.sleep(0.5)
        assert set(got["camera"]) == set(got["orchestrator"]) == {"arm"}
        assert set(got["vision"]) <= {"vision"}  # vision may not subscribe: its own puts only
        assert alive == [keys.alive("arm")]
        for x in [*subs, watch, *fakes, real, *pubs.values()]:
            x.undeclare()


def test_one_router_serves_several_stations(lab: Lab) -> None:
    """A vision worker of station `*` answers every station; one of `local` only `local`."""
    every = Keys("*")
    with lab.session("vision-all") as shared, lab.session("vision") as local_vision, \
            lab.session("orchestrator") as orch, lab.session("orch-b") as orch_b:
        q = shared.declare_queryable(every.vision_segment, lambda x: x.reply(x.key_expr, "all"))
        token = shared.liveliness().declare_token(every.alive("vision"))
        for s, station in ((orch, "local"), (orch_b, "b")):
            key = Keys(station).vision_segment
            assert wait_for(lambda s=s, key=key: _replies(s, key) == ["all"], timeout=10), station
            # its token is seen alive by each station (local's may list its arm service too)
            assert wait_for(lambda s=s, station=station: every.alive("vision") in [
                str(r.ok.key_expr) for r in s.liveliness().get(Keys(station).alive_all,
                                                               timeout=1.0)
                if r.ok is not None], timeout=10), station
        q.undeclare()
        assert wait_for(lambda: _replies(orch, KEYS.vision_segment) == [], timeout=10)
        # local's own vision worker may not declare every station's key (not even for local:
        # serve_all_stations needs a `--station '*'` identity); its own key answers local only
        wide = local_vision.declare_queryable(every.vision_segment,
                                              lambda x: x.reply(x.key_expr, "wide"))
        mine = local_vision.declare_queryable(KEYS.vision_segment,
                                              lambda x: x.reply(x.key_expr, "local"))
        assert wait_for(lambda: _replies(orch, KEYS.vision_segment) == ["local"], timeout=10)
        assert _replies(orch_b, Keys("b").vision_segment) == []  # and never b's
        for x in (wide, mine, token):
            x.undeclare()


def test_an_identity_of_another_station_cannot_serve_this_stations_keys(lab: Lab) -> None:
    """Station b's ik (same role, other station) never answers the local orchestrator."""
    asked: list[str] = []
    b = Keys("b")
    with lab.session("ik-b") as ik_b, lab.session("ik") as ik, \
            lab.session("orchestrator") as orch, lab.session("orch-b") as orch_b:
        def answer(q: zenoh.Query) -> None:
            if not str(q.key_expr).startswith("colonypick/b/"):  # b's own queries may reach it
                asked.append(str(q.key_expr))
            q.reply(q.key_expr, "ik-b")

        impostors = [ik_b.declare_queryable(k, answer)
                     for k in (KEYS.ik_solve, Keys("*").ik_solve, KEYS.ik_fk)]
        own = ik_b.declare_queryable(b.ik_solve, answer)
        real = ik.declare_queryable(KEYS.ik_solve, lambda q: q.reply(q.key_expr, "ik"))
        # the positive control: ik-b's declarations do reach the router, for its own station
        assert wait_for(lambda: _replies(orch_b, b.ik_solve) == ["ik-b"], timeout=10)
        assert wait_for(lambda: _replies(orch, KEYS.ik_solve) == ["ik"], timeout=10)
        time.sleep(0.5)
        assert _replies(orch, KEYS.ik_solve) == ["ik"]  # only the real answer
        real.undeclare()
        assert wait_for(lambda: _replies(orch, KEYS.ik_solve) == [], timeout=10)  # or none
        assert _replies(orch, KEYS.ik_fk) == []
        assert _replies(orch_b, b.ik_solve) == ["ik-b"]  # while b's own still answers b
        assert asked == []  # the router never passed a local query to station b's ik
        for x in (*impostors, own):
            x.undeclare()


@needs_simavr
def test_the_orchestrator_of_another_station_cannot_move_this_stations_arm(
        lab: Lab, arm: object) -> None:
    with lab.session("orchestrator") as orch, lab.session("orch-b") as orch_b:
        assert abs((_move(orch, 0.15).reached or {})["base_yaw"] - 0.15) < 0.02
        with pytest.raises((NoReply, CallTimeout)):  # dropped by the router
            call(orch_b, KEYS.arm_move, MoveRequest(joints={"base_yaw": -0.25}, duration_s=0.3),
                 MoveReply, timeout_s=3)
        with pytest.raises((NoReply, CallTimeout)):
            call(orch_b, KEYS.arm_home, Empty(), JointsReply, timeout_s=2)
        with pytest.raises((NoReply, CallTimeout)):  # nor stop it: station b's arm is its own
            _joints(orch_b)
        assert abs(_joints(orch)["base_yaw"] - 0.15) < 0.02  # it never moved for station b


@needs_simavr
def test_everyone_listed_can_stop_the_arm(lab: Lab, arm: object) -> None:
    for name in LISTED:
        with lab.session(name) as s:
            assert "base_yaw" in _joints(s), name
    with lab.session("dashboard") as dash, pytest.raises((NoReply, CallTimeout)):
        _joints(dash)


def test_a_certificate_of_another_ca_is_refused(lab: Lab, tmp_path: Path) -> None:
    other = tmp_path / "other"
    secure.init(other, ["orchestrator"])  # the right name, the wrong CA
    cfg = (other / "orchestrator.json5").read_text()
    # it trusts the lab's CA (so it would accept the router): only its own certificate is wrong
    cfg = cfg.replace(str(other / "certs" / "ca.pem"), str(lab.dir / "certs" / "ca.pem"))
    (other / "orchestrator.json5").write_text(cfg)
    with pytest.raises(BusError):
        open_session(BusConfig(connect=[lab.endpoint],
                               zenoh_config=str(other / "orchestrator.json5"))).close()
    with lab.session("orchestrator") as s:  # the lab's own still gets in
        assert s.info.zid() is not None


def test_a_client_without_a_certificate_is_refused(lab: Lab, tmp_path: Path) -> None:
    cfg = _config(lab.dir / "view.json5")
    tls = cfg["transport"]["link"]["tls"]
    del tls["connect_private_key"], tls["connect_certificate"]
    tls["enable_mtls"] = False
    (tmp_path / "anon.json5").write_text(json.dumps(cfg))
    with pytest.raises(BusError):
        open_session(BusConfig(connect=[lab.endpoint],
                               zenoh_config=str(tmp_path / "anon.json5"))).close()
    plain = lab.endpoint.replace("tls/", "tcp/").replace("localhost", "127.0.0.1")
    with pytest.raises(BusError):  # nor over plain TCP
        open_session(BusConfig(connect=[plain])).close()


# Each (rule kind, message) that `secure.acl` grants, and the flow that stops without it.
NEEDED = {
    ("serve", "declare_queryable"): "query", ("serve", "reply"): "query",
    ("serve-asked", "query"): "query", ("call", "query"): "query",
    ("call-answered", "reply"): "query",
    ("publish", "put"): "publish", ("publish-heard", "declare_subscriber"): "publish",
    ("subscribe", "declare_subscriber"): "publish", ("subscribe-fed", "put"): "publish",
    ("token", "liveliness_token"): "list", ("liveliness", "liveliness_query"): "list",
    ("liveliness", "declare_liveliness_subscriber"): "follow",
    ("liveliness-fed", "liveliness_token"): "list",
}


def _flows(d: Path, router_cfg: dict, timeout: float, only: str | None = None
           ) -> dict[str, bool]:
    """Run a router from `router_cfg` in-process; try each flow (or `only`) from the arm."""
    port = free_port()
    conf = zenoh.Config.from_json5(json.dumps(router_cfg))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    ep = f"tls/localhost:{port}"

    def client(name: str) -> zenoh.Session:
        return open_session(BusConfig(connect=[ep], zenoh_config=str(d / f"{name}.json5")))

    with zenoh.open(conf), client("arm") as arm, client("orchestrator") as orch, \
            client("camera") as cam, client("vision") as vision:
        q = arm.declare_queryable(KEYS.arm_move, lambda x: x.reply(x.key_expr, "arm"))
        token = arm.liveliness().declare_token(KEYS.alive("arm"))
        got: list[int] = []
        seen: list[int] = []
        sub = cam.declare_subscriber(KEYS.arm_state, lambda _s: got.append(1))
        watch = orch.liveliness().declare_subscriber(KEYS.alive_all, lambda _s: seen.append(1),
                                                     history=True)
        pub = arm.declare_publisher(KEYS.arm_state)

        def asked() -> bool:
            return [r.ok.payload.to_string() for r in orch.get(KEYS.arm_move, timeout=0.5)
                    if r.ok is not None] == ["arm"]

        def listed() -> bool:
            return any(r.ok is not None for r in vision.liveliness().get(KEYS.alive_all,
                                                                         timeout=0.5))

        if only in (None, "publish"):
            # a client publishes everything until the router has told it which subscribers
            # exist, and then only where it knows of one: look at that steady state
            time.sleep(1.0)
        checks = {"query": asked, "publish": lambda: pub.put("x") or bool(got),
                  "list": listed, "follow": lambda: bool(seen)}
        out = {name: wait_for(check, timeout=timeout, interval=0.1)
               for name, check in checks.items() if only in (None, name)}
        for x in (q, token, sub, watch):
            x.undeclare()
    return out


FLOW_WAIT_S = 8.0
"""How long a flow is given to pass: the same for the full rules and for each one taken out."""


def test_every_message_the_rules_grant_is_needed(tmp_path: Path) -> None:
    """The ACL grants nothing it does not need: each message taken out stops its flow.

    A flow is "stopped" only if it did not pass in as long a wait as the full rules are given.
    """
    secure.init(tmp_path, ["orchestrator", "camera", "vision", "arm"])
    base = _config(tmp_path / "router.json5")
    assert all(_flows(tmp_path, base, timeout=FLOW_WAIT_S).values())
    used = {(r["id"].split("/", 1)[1], m) for r in base["access_control"]["rules"]
            for m in r["messages"]}
    assert used == set(NEEDED)  # a new kind of grant needs its line here, and its proof

    def without(kind: str, message: str, flow: str) -> bool:
        cfg = json.loads(json.dumps(base))
        for r in cfg["access_control"]["rules"]:
            if r["id"].split("/", 1)[1] == kind:
                r["messages"] = [m for m in r["messages"] if m != message] or ["delete"]
        return _flows(tmp_path, cfg, timeout=FLOW_WAIT_S, only=flow)[flow]

    with ThreadPoolExecutor(max_workers=7) as pool:  # each its own router: they mostly wait
        still = {k: pool.submit(without, *k, flow) for k, flow in NEEDED.items()}
        assert [k for k, f in still.items() if f.result()] == []  # each one stopped its flow


# the stack ----------------------------------------------------------------------------------------


@needs_simavr
def test_up_secure_refuses_identities_of_another_station(tmp_path: Path) -> None:
    """A folder made for station local, run as station b: every key would be denied in silence,
    so up refuses before it starts anything, saying which identities and what to run."""
    d = tmp_path / "lab"
    assert run_cli("secure", "init", "--dir", str(d)).returncode == 0
    out = run_cli("up", "--sim", "--secure", str(d), "--station", "b", "--port", str(free_port()))
    assert out.returncode == ExitCode.USAGE, out.stderr
    assert "not of station 'b'" in out.stderr and "orchestrator (local)" in out.stderr
    assert "--station local" in out.stderr


def test_up_secure_runs_the_stack_that_the_operator_sees_and_view_runs(tmp_path: Path) -> None:
    d = tmp_path / "lab"
    t0 = time.monotonic()
    assert run_cli("secure", "init", "--dir", str(d)).returncode == 0
    init_s = time.monotonic() - t0
    port = free_port()
    log = open(tmp_path / "up.log", "w")  # noqa: SIM115
    up = subprocess.Popen(
        colonypick_cmd("up", "--sim", "--secure", str(d), "--port", str(port)),
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=log, stderr=subprocess.STDOUT)
    who = ["--connect", f"tls/localhost:{port}", "--zenoh-config"]
    try:
        def status(name: str) -> subprocess.CompletedProcess[str]:
            return run_cli("status", "--json", *who, str(d / f"{name}.json5"), timeout=30)

        def live(name: str) -> set[str]:
            r = status(name)
            if r.returncode != 0:
                return set()
            return {s["service"] for s in json.loads(r.stdout.splitlines()[-1])["services"]}

        every = {"camera", "vision", "ik", "arm", "orchestrator"}
        assert wait_for(lambda: live("operator") == every, timeout=240, interval=1), \
            (tmp_path / "up.log").read_text()[-3000:]
        r = run_cli("run", "--max-colonies", "1", "--json", "--timeout", "120", *who,
                    str(d / "view.json5"), timeout=180)
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads(r.stdout.splitlines()[-1])["picked"] == 1
        r = run_cli("stop", *who, str(d / "vision.json5"), timeout=30)
        assert r.returncode == 0 and "arm stopped" in r.stdout, r.stderr
        r = run_cli("query", "arm/home", "--timeout", "2", *who, str(d / "view.json5"))
        assert r.returncode == 2, r.stdout  # no reply: view may not move the arm
        r = run_cli("secure", "issue", "dashboard", "--dir", str(d))
        assert r.returncode == 0
        r = status("dashboard")  # a new name sees nothing (even before a restart)
        assert r.returncode == 0, r.stderr  # it got onto the network, and asked
        assert json.loads(r.stdout.splitlines()[-1])["services"] == []  # and no token reached it
        assert live("operator") == every  # while they are all alive
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=60)
        log.close()
    assert init_s < 10
