"""`colonypick secure`: the lab's CA, one certificate per identity, and a deny-by-default router.

`init` makes, in one folder::

    DIR/ca-key.pem                 the CA's private key (0600; keep it off the lab machines)
    DIR/certs/ca.pem               the CA certificate every process trusts
    DIR/certs/<name>.pem           one certificate per identity (CN = the name)
    DIR/certs/<name>-key.pem       its private key (0600)
    DIR/router.json5               the router: mTLS listener, access control, default deny
    DIR/<name>.json5               one client config per identity (mTLS, its own key pair)
    DIR/identities.json            the identities, their roles and stations (what `issue` adds to)

`issue NAME` adds one identity signed by the same CA and writes `router.json5` again. The access
control of `router.json5` is generated from the endpoint table (`colonypick.schemas.endpoints`):
nothing is allowed that `grants` does not list, and a name whose role is not one of `ROLES` gets
nothing at all (its certificate gets it onto the network, never onto a key).

Every identity belongs to one station (`--station`, default `local`): its rules name that
station's keys only (`colonypick/local/arm/move`), so one router serves several stations and an
identity of station `b` can neither serve nor ask station `local`'s keys. An identity of station
`*` (given explicitly) spans every station: a vision worker shared by several stations. Only the
liveliness tokens of every station may be listed and followed by every listed identity (they say
which services are alive, nothing more); each identity holds only its own station's token.
docs/deployment.md, Security for multi-machine labs, shows the files.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from colonypick.schemas.endpoints import SERVICES, TABLE, Endpoint
from colonypick.schemas.keys import PREFIX, check_station

ROLES: tuple[str, ...] = ("router", "orchestrator", "camera", "vision", "ik", "arm", "operator",
                          "view")
"""The built-in roles; `init` makes one identity of each name by default."""

DEFAULT_IDENTITIES: tuple[str, ...] = ROLES

DEFAULT_STATION = "local"
"""The station of `init` unless `--station` names another (the services' default station too)."""
ALL_STATIONS = "*"
"""The station of an identity that spans every station (never a default: `--station '*'`)."""

MANIFEST = "identities.json"
CA_KEY = "ca-key.pem"
CERTS = "certs"

DEFAULT_PORT = 7447
CA_DAYS = 3650
CERT_DAYS = 825

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,62}$")
_HOST_RE = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                      r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")

# The services' own calls of each other, beyond what every identity may ask. The orchestrator
# drives a run: every queryable of the camera, vision, ik and arm (`_needs`); the sim camera
# renders the arm where `arm/state` says, through `ik/fk`.
_SERVICE_CALLS: dict[str, tuple[str, ...]] = {
    "camera": ("ik/fk",),
}
_SERVICE_SUBSCRIBES: dict[str, tuple[str, ...]] = {
    "camera": ("arm/state",),
    "orchestrator": ("arm/state",),
}
# the arm's endpoints that do not move it; every other arm queryable is motion (fails closed)
ARM_SAFE: tuple[str, ...] = ("stop", "info")
# what `view` may ask of the orchestrator, beyond `_ALWAYS`: start, control and follow runs. A
# new orchestrator endpoint is not in it (fails closed): `destinations` (whose `retire` sends the
# next run to a used plate's A1) is the operator's.
VIEW_CALLS: tuple[str, ...] = ("orchestrator/run", "orchestrator/control", "orchestrator/status",
                               "orchestrator/info")
# what every listed identity may ask: halt the arm, and each service's info and status
_ALWAYS: tuple[str, ...] = ("arm/stop", "orchestrator/status")
# who follows the services' liveliness tokens (the others may list them once: `status`)
_WATCHERS: tuple[str, ...] = ("orchestrator", "operator", "view")


class SecureError(Exception):
    """A refused `secure` command: bad name, existing CA, unknown identity or role."""


def check_name(name: str) -> str:
    """`name` if it is a valid identity name (lowercase letters, digits, `_`, `-`)."""
    if not _NAME_RE.match(name):
        raise SecureError(
            f"invalid identity name {name!r}: use 1-63 lowercase letters, digits, '_' and '-', "
            "starting with a letter or digit"
        )
    return name


def check_host(host: str) -> str:
    """`host` if it is an IP address or a DNS name the router's certificate can carry."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOST_RE.match(host):
            raise SecureError(f"invalid --host {host!r}: give a DNS name or an IP address"
                              ) from None
    return host


def check_station_name(station: str) -> str:
    """`station` if it is a station name or `*` (every station)."""
    try:
        return check_station(station)
    except ValueError as exc:
        raise SecureError(f"invalid --station: {exc}") from None


def check_role(role: str | None) -> str | None:
    """`role` if it is None or one of `ROLES`."""
    if role is not None and role not in ROLES:
        raise SecureError(f"unknown role {role!r}; the roles are {', '.join(ROLES)}")
    return role


# grants -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grants:
    """What one role may do, as endpoint paths (`<service>/<endpoint>`).

    Attributes:
        serves: queryables it may declare (and so be asked, and answer).
        publishes: keys it may publish on.
        token: the liveliness token it may declare (`alive/<service>`), or None.
        calls: queryables it may query.
        subscribes: publishers it may subscribe to.
        watches: it may subscribe to the liveliness tokens (else only query them).
    """

    serves: tuple[str, ...] = ()
    publishes: tuple[str, ...] = ()
    token: str | None = None
    calls: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    watches: bool = False


def _paths(rows: Iterable[Endpoint]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(e.path for e in rows))


def arm_motion() -> tuple[str, ...]:
    """The arm's queryables that move it: every one but `ARM_SAFE` (from the table)."""
    return _paths(e for e in TABLE if e.service == "arm" and e.kind == "queryable"
                  and e.name not in ARM_SAFE)


def _always() -> tuple[str, ...]:
    return _paths(e for e in TABLE if e.kind == "queryable"
                  and (e.name == "info" or e.path in _ALWAYS))


def grants(role: str | None) -> Grants:
    """The grants of a role; None (an identity without a role) and `router` get nothing."""
    if role is None or role == "router":
        return Grants()
    check_role(role)
    queryables = [e for e in TABLE if e.kind == "queryable"]
    publishers = [e for e in TABLE if e.kind == "publisher"]
    calls: list[str] = list(_always())
    subscribes: list[str] = []
    if role == "operator":  # jogging and calibration: every queryable, every stream
        calls += _paths(queryables)
        subscribes += _paths(publishers)
    elif role == "view":  # start and control runs, watch them
        calls += VIEW_CALLS
        subscribes += ["camera/preview", "orchestrator/events"]
    elif role == "orchestrator":
        calls += _paths(e for e in queryables if e.service != "orchestrator")
    calls += _SERVICE_CALLS.get(role, ())
    subscribes += _SERVICE_SUBSCRIBES.get(role, ())
    own = [e for e in TABLE if e.service == role]
    return Grants(
        serves=_paths(e for e in own if e.kind == "queryable"),
        publishes=_paths(e for e in own if e.kind == "publisher"),
        token=f"alive/{role}" if role in SERVICES else None,
        calls=_in_table_order(calls),
        subscribes=_in_table_order(subscribes),
        watches=role in _WATCHERS,
    )


def _in_table_order(paths: Iterable[str]) -> tuple[str, ...]:
    """`paths` in the endpoint table's order; a path the table does not have is a bug here."""
    wanted = set(paths)
    unknown = wanted - {e.path for e in TABLE}
    if unknown:
        raise KeyError(f"colonypick.secure grants {sorted(unknown)}, not in the endpoint table")
    return tuple(e.path for e in TABLE if e.path in wanted)


def _k(path: str, station: str) -> str:
    return f"{PREFIX}/{station}/{path}"


def subject_id(role: str, station: str) -> str:
    """The id of the subject (and policy) of `role`'s identities of `station`: `ik@local`."""
    return f"{role}@{station}"


def acl(identities: dict[str, str | None], stations: dict[str, str] | None = None,
        default_station: str = DEFAULT_STATION) -> dict[str, Any]:
    """The router's `access_control` section for `{identity: role}`, default deny.

    `stations` gives each identity's station (else `default_station`). Each (role, station) with
    at least one identity is one subject (its identities' certificate common names) with its own
    rules, on that station's keys (`colonypick/<station>/...`; `*`: every station's). How a
    message passes the router: the caller's `query` comes in (ingress) and goes out to the server
    (egress); the server's `reply` comes in and goes out to the caller. So a queryable only ever
    gets queries, and its replies only ever reach anyone, when its identity holds the serve rule
    of that key: an impostor's declaration, the queries to it and its replies are all denied,
    and so are those of a service of another station on this station's keys.
    """
    stations = dict(stations or {})
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    by_subject: dict[tuple[str, str], list[str]] = {}
    for name, role in sorted(identities.items()):
        if role is not None and role != "router":
            station = check_station_name(stations.get(name, default_station))
            by_subject.setdefault((role, station), []).append(name)
    for (role, station), names in sorted(by_subject.items(),
                                         key=lambda x: (ROLES.index(x[0][0]), x[0][1])):
        # a subject with no names must never exist (it could match anyone): none is made here
        g = grants(role)
        sid = subject_id(role, station)
        mine: list[dict[str, Any]] = []

        def rule(what: str, flow: str, messages: list[str], paths: Sequence[str],
                 sid: str = sid, station: str = station, mine: list[dict[str, Any]] = mine
                 ) -> None:
            if paths:
                mine.append({"id": f"{sid}/{what}", "permission": "allow", "flows": [flow],
                             "messages": messages,
                             "key_exprs": [_k(p, station) for p in paths]})

        rule("serve", "ingress", ["declare_queryable", "reply"], g.serves)
        rule("serve-asked", "egress", ["query"], g.serves)
        rule("publish", "ingress", ["put"], g.publishes)
        # a client publishes only once it knows of a subscriber: their declarations reach it
        rule("publish-heard", "egress", ["declare_subscriber"], g.publishes)
        rule("token", "ingress", ["liveliness_token"], [g.token] if g.token else [])
        rule("call", "ingress", ["query"], g.calls)
        rule("call-answered", "egress", ["reply"], g.calls)
        rule("subscribe", "ingress", ["declare_subscriber"], g.subscribes)
        rule("subscribe-fed", "egress", ["put"], g.subscribes)
        # which services are alive, of every station: a shared worker's `colonypick/*/alive/...`
        # token reaches each station's orchestrator, and `status` lists it
        every = ALL_STATIONS
        rule("liveliness", "ingress",
             ["liveliness_query", *(["declare_liveliness_subscriber"] if g.watches else [])],
             ["alive/*"], station=every)
        rule("liveliness-fed", "egress", ["liveliness_token"], ["alive/*"], station=every)
        rules += mine
        subjects.append({"id": sid, "cert_common_names": names})
        policies.append({"id": sid, "rules": [r["id"] for r in mine], "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _braces(paths: Sequence[str]) -> str:
    """`arm/{move,stop}, ik/solve`: paths grouped by service, in table order."""
    by: dict[str, list[str]] = {}
    for p in paths:
        service, _, name = p.partition("/")
        by.setdefault(service, []).append(name)
    return ", ".join(f"`{s}/{n[0]}`" if len(n) == 1 else f"`{s}/{{{','.join(n)}}}`"
                     for s, n in by.items()) or "-"


def permission_table() -> list[tuple[str, ...]]:
    """One row per role, as the table of docs/deployment.md shows it.

    The columns: role, declares (queryables and liveliness token), publishes, may query, may
    subscribe to, liveliness (`follows` the tokens or only `lists` them).
    """
    rows: list[tuple[str, ...]] = []
    for role in ROLES:
        g = grants(role)
        live = "-" if role == "router" else ("follows" if g.watches else "lists")
        rows.append((role, _braces([*g.serves, *([g.token] if g.token else [])]),
                     _braces(g.publishes), _braces(g.calls), _braces(g.subscribes), live))
    return rows


def permission_markdown() -> str:
    """`permission_table` as the Markdown table of docs/deployment.md."""
    head = ("| identity | declares | publishes | may query | may subscribe to | liveliness |\n"
            "| --- | --- | --- | --- | --- | --- |\n")
    return head + "".join("| " + " | ".join(r) + " |\n" for r in permission_table())


# files --------------------------------------------------------------------------------------------


def _write_private(path: Path, data: bytes) -> None:
    """Write `data` to a new file readable by its owner only (0600), replacing an old one."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # whatever the umask


_STRINGS = re.compile(r'\[\s+("[^"\n]*"(?:,\s+"[^"\n]*")*)\s+\]')


def _json5(obj: dict[str, Any], comment: str) -> str:
    """JSON (which JSON5 reads) with each list of strings on one line when it fits."""

    def one_line(m: re.Match[str]) -> str:
        flat = "[" + ", ".join(re.findall(r'"[^"\n]*"', m.group(1))) + "]"
        return flat if len(flat) <= 72 else m.group(0)

    return f"// {comment}\n" + _STRINGS.sub(one_line, json.dumps(obj, indent=2)) + "\n"


def tls_section(d: Path, name: str, side: str) -> dict[str, Any]:
    """`transport.link.tls` of `name`: the CA, its key pair on the `listen` or `connect` side."""
    certs = d / CERTS
    return {
        "root_ca_certificate": str(certs / "ca.pem"),
        f"{side}_private_key": str(certs / f"{name}-key.pem"),
        f"{side}_certificate": str(certs / f"{name}.pem"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def router_config(d: Path, m: Manifest) -> dict[str, Any]:
    """The router's Zenoh config: mTLS on the manifest's listener, access control from `acl`."""
    return {
        "mode": "router",
        "listen": {"endpoints": [m.listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls_section(d, "router", "listen")}},
        "access_control": acl(m.identities, m.stations, m.station),
    }


def client_config(d: Path, name: str, connect: str) -> dict[str, Any]:
    """The Zenoh client config of identity `name`: mTLS to `connect` with its own key pair."""
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls_section(d, name, "connect")}},
    }


@dataclass
class Manifest:
    """`DIR/identities.json`: the identities, their roles and stations, the router's endpoints.

    Attributes:
        identities: each identity's role (None: it gets nothing).
        hosts: the names and addresses the clients dial the router by.
        port: the router's TLS port.
        station: the station of `init` (what `issue` gives a new identity by default).
        stations: each identity's station (`*`: every station); one not named is `station`'s.
    """

    identities: dict[str, str | None]
    hosts: list[str]
    port: int
    station: str = DEFAULT_STATION
    stations: dict[str, str] = field(default_factory=dict)

    def station_of(self, name: str) -> str:
        """The station of identity `name`."""
        return self.stations.get(name, self.station)

    @property
    def listen(self) -> str:
        """The router's listener: every interface, `port`."""
        return f"tls/0.0.0.0:{self.port}"

    @property
    def connect(self) -> str:
        """Where the clients dial: the first `--host` given, else localhost."""
        host = self.hosts[0] if self.hosts else "localhost"
        return f"tls/{f'[{host}]' if ':' in host else host}:{self.port}"

    @classmethod
    def load(cls, d: Path) -> Manifest:
        """Read `DIR/identities.json`.

        Each identity is `{"role": ..., "station": ...}`. A file of before the stations (each
        identity only its role, no `station`) is read as `init`'s default station, `local`, for
        every identity: what the services of such a lab run as unless configured otherwise.
        """
        path = d / MANIFEST
        try:
            data = json.loads(path.read_text())
            station = check_station_name(str(data.get("station", DEFAULT_STATION)))
            roles: dict[str, str | None] = {}
            stations: dict[str, str] = {}
            for name, v in dict(data["identities"]).items():
                if isinstance(v, dict):
                    roles[name] = check_role(v["role"])
                    stations[name] = check_station_name(str(v.get("station", station)))
                else:  # the old form: the role alone
                    roles[name] = check_role(v)
                    stations[name] = station
            return cls(roles, list(data["hosts"]), int(data["port"]), station, stations)
        except FileNotFoundError:
            raise SecureError(f"{path} not found: run `colonypick secure init --dir {d}` first"
                              ) from None
        except (ValueError, KeyError, TypeError, AttributeError, SecureError) as exc:
            raise SecureError(f"{path} is not a colonypick identities file: {exc}") from exc

    def save(self, d: Path) -> None:
        """Write `DIR/identities.json`."""
        ids = {n: {"role": r, "station": self.station_of(n)} for n, r in self.identities.items()}
        (d / MANIFEST).write_text(json.dumps(
            {"identities": ids, "station": self.station, "hosts": self.hosts, "port": self.port},
            indent=2) + "\n")


# certificates -------------------------------------------------------------------------------------


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)  # a little clock skew


def _new_key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(key.private_bytes(serialization.Encoding.PEM,
                                   serialization.PrivateFormat.PKCS8,
                                   serialization.NoEncryption()))


def _cert_pem(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(d: Path, name: str = "colonypick lab CA") -> None:
    """A new self-signed CA (ECDSA P-256, 10 years) in `DIR/ca-key.pem`, `DIR/certs/ca.pem`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(_now()).not_valid_after(_now() + dt.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    (d / CERTS).mkdir(parents=True, exist_ok=True)
    _write_private(d / CA_KEY, _key_pem(key))
    (d / CERTS / "ca.pem").write_bytes(_cert_pem(cert))


def _load_ca(d: Path) -> tuple[Any, Any]:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        key = serialization.load_pem_private_key((d / CA_KEY).read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate((d / CERTS / "ca.pem").read_bytes())
    except FileNotFoundError as exc:
        raise SecureError(f"no CA in {d} ({exc.filename}): run `colonypick secure init`"
                          ) from None
    return key, cert


def _san(names: Iterable[str]) -> list[Any]:
    from cryptography import x509

    out: list[Any] = []
    for n in dict.fromkeys(names):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def make_cert(d: Path, name: str, hosts: Sequence[str] = ()) -> None:
    """Key pair + certificate of identity `name` (CN = name) signed by the CA of `d`.

    The router's certificate names `localhost`, `127.0.0.1`, `router` (the compose host) and
    every one of `hosts` (the names and addresses the clients dial).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_key, ca_cert = _load_ca(d)
    key = _new_key()
    names = ["localhost", "127.0.0.1", "router", *hosts] if name == "router" else [name]
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(_now()).not_valid_after(_now() + dt.timedelta(days=CERT_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(_san(names)), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_private(d / CERTS / f"{name}-key.pem", _key_pem(key))
    (d / CERTS / f"{name}.pem").write_bytes(_cert_pem(cert))


# commands -----------------------------------------------------------------------------------------


def write_configs(d: Path, m: Manifest) -> list[Path]:
    """`router.json5` from the manifest, and the client config of every identity but router."""
    written = [d / "router.json5"]
    (d / "router.json5").write_text(_json5(
        router_config(d, m),
        "made by `colonypick secure`: do not edit, run `colonypick secure issue` instead"))
    for name in m.identities:
        if name == "router":
            continue
        p = d / f"{name}.json5"
        p.write_text(_json5(client_config(d, name, m.connect),
                            f"identity {name} (role {m.identities[name] or 'none'}, station "
                            f"{m.station_of(name)})"))
        written.append(p)
    return written


def init(d: Path, identities: Sequence[str] = DEFAULT_IDENTITIES, *, hosts: Sequence[str] = (),
         port: int = DEFAULT_PORT, roles: dict[str, str] | None = None,
         station: str = DEFAULT_STATION, force: bool = False) -> Manifest:
    """A new CA in `d`, a key pair and certificate per identity, the router and client configs.

    An identity named after a role (`ROLES`) has that role; another name has the role `roles`
    gives it, or none (it gets nothing). `router` is always made (the router needs it). Every
    identity belongs to `station` (its rules name that station's keys; `*`: every station's).

    Raises:
        SecureError: `d` already holds a CA (and not `force`), or a name or role is invalid.
    """
    names = list(dict.fromkeys(["router", *(check_name(n) for n in identities)]))
    check_station_name(station)
    roles = dict(roles or {})
    for r in roles.values():
        check_role(r)
    if not 0 < port < 65536:
        raise SecureError(f"invalid port {port}: 1-65535")
    for h in hosts:
        check_host(h)  # before anything is written
    d = d.absolute()  # the configs name their files by absolute path
    if (d / CA_KEY).exists() and not force:
        raise SecureError(f"{d / CA_KEY} exists: this folder already has a CA (its certificates "
                          "would stop working); use `secure issue` to add an identity, or "
                          "--force to start over")
    if (d / MANIFEST).exists():  # --force: the old identities' files go with their CA
        old = Manifest.load(d)
        for n in old.identities:
            for f in (d / CERTS / f"{n}.pem", d / CERTS / f"{n}-key.pem", d / f"{n}.json5"):
                f.unlink(missing_ok=True)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    make_ca(d)
    m = Manifest({n: roles.get(n, n if n in ROLES else None) for n in names}, list(hosts), port,
                 station, {n: station for n in names})
    for n in names:
        make_cert(d, n, hosts)
    m.save(d)
    write_configs(d, m)
    return m


def issue(d: Path, name: str, *, role: str | None = None, station: str | None = None,
          force: bool = False) -> Manifest:
    """Add identity `name` signed by the CA of `d`; write `router.json5` again.

    Its role is `role`, or its name when that is one of `ROLES`, or none (it gets nothing). Its
    station is `station`, else the station of `init` (`*`: every station). With `force` an
    existing identity keeps its role and station unless `role` or `station` is given.

    Raises:
        SecureError: no CA in `d`, `name` exists already (and not `force`), bad name or role.
    """
    check_name(name)
    check_role(role)
    if station is not None:
        check_station_name(station)
    d = d.absolute()
    m = Manifest.load(d)
    if name in m.identities and not force:
        raise SecureError(f"identity {name!r} exists already in {d} (role "
                          f"{m.identities[name] or 'none'}); --force issues it a new key pair")
    _load_ca(d)
    if name not in m.identities:
        m.identities[name] = name if name in ROLES else None
        m.stations[name] = m.station
    # --force: a new key pair; its role and station stay unless given
    if role is not None:
        m.identities[name] = role
    if station is not None:
        m.stations[name] = station
    make_cert(d, name, m.hosts)
    m.save(d)
    write_configs(d, m)
    return m


def register(subparsers: Any) -> None:
    """Add `colonypick secure init | issue` to the main CLI."""
    p = subparsers.add_parser("secure", help="the lab's CA, certificates and deny-by-default "
                              "router config (docs/deployment.md)")
    sub = p.add_subparsers(dest="secure_command", metavar="COMMAND", required=True)
    q = sub.add_parser("init", help="make the CA, one certificate per identity, router.json5 and "
                       "a client config per identity")
    q.add_argument("--dir", required=True, help="folder to write (0700)")
    q.add_argument("--identities", default=",".join(DEFAULT_IDENTITIES),
                   help="comma-separated identity names")
    q.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="a name or address the clients dial the router by (repeatable); the "
                   "first one goes into the client configs")
    q.add_argument("--port", type=int, default=DEFAULT_PORT, help="the router's TLS port")
    q.add_argument("--station", default=DEFAULT_STATION,
                   help="the station the identities belong to: their rules name only its keys "
                   "(default %(default)s; '*' spans every station)")
    q.add_argument("--force", action="store_true", help="replace an existing CA (every old "
                   "certificate stops working)")
    q.set_defaults(func=cmd_init)
    q = sub.add_parser("issue", help="add one identity signed by the same CA; rewrite "
                       "router.json5")
    q.add_argument("name", help="the identity (the certificate's common name)")
    q.add_argument("--dir", required=True, help="the folder of `secure init`")
    q.add_argument("--role", default=None, choices=ROLES,
                   help="what it may do (default: its name's role if it is one, else "
                   "nothing; with --force: its role so far)")
    q.add_argument("--station", default=None,
                   help="the station it belongs to (default: that of `secure init`; '*': every "
                   "station, e.g. a vision worker shared by several stations)")
    q.add_argument("--force", action="store_true", help="issue an existing identity again")
    q.set_defaults(func=cmd_issue)


def _summary(d: Path, m: Manifest) -> str:
    roles = ", ".join(f"{n} ({r or 'no role: nothing allowed'})" for n, r in m.identities.items())
    roles += f"; station {m.station}"
    return f"{d}: identities {roles}; router {m.listen}, clients dial {m.connect}"


def cmd_init(args: Any) -> int:
    """`colonypick secure init`."""
    import sys
    import time

    from colonypick.services.common.exitcodes import USAGE, ExitCode

    t0 = time.monotonic()
    names = [n.strip() for n in args.identities.split(",") if n.strip()]
    try:
        m = init(Path(args.dir), names, hosts=args.host, port=args.port, station=args.station,
                 force=args.force)
    except SecureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    print(f"{_summary(Path(args.dir), m)} ({time.monotonic() - t0:.2f} s)")
    return ExitCode.OK


def cmd_issue(args: Any) -> int:
    """`colonypick secure issue`."""
    import sys

    from colonypick.services.common.exitcodes import USAGE, ExitCode

    try:
        m = issue(Path(args.dir), args.name, role=args.role, station=args.station,
                  force=args.force)
    except SecureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USAGE
    print(f"issued {args.name} (role {m.identities[args.name] or 'none: nothing allowed'}, "
          f"station {m.station_of(args.name)}); "
          f"{Path(args.dir) / 'router.json5'} written again: restart the router")
    return ExitCode.OK
