"""Property-based fuzzing of every queryable of the contract against the live services.

The whole station (camera and arm simulated: the rendered camera, the real firmware in simavr;
the shipped U-Net and IK model; the orchestrator with a fresh journal) runs as `colonypick serve`
processes on a loopback router, once for the module. For every queryable of the endpoint table
(`schemas/endpoints.py`, nothing listed by hand) hypothesis sends requests of two kinds:

- arbitrary payloads: bytes that are not UTF-8, JSON of every type (wrong types, huge and negative
  numbers, NaN and Infinity, long strings, nested junk), deep nesting, megabyte strings;
- mutations of a valid request built from the request model's own fields: a field set to junk or
  to an edge value, removed, or an unknown field added.

Every reply must be the endpoint's reply model or a typed `ErrorReply` whose code is one of
`ERROR_CODES` and never `internal` (bad input is the caller's fault, not the service's), no request
goes unanswered, and the service still answers `info` afterwards. A run the orchestrator accepts is
aborted at once (and the end of that test waits until it is over), so the arm never moves for long.

The examples are derandomized: the same ones on every run, so a failure in CI reproduces anywhere.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from colonypick.schemas.common import ERROR_CODES, Empty, ErrorReply
from colonypick.schemas.endpoints import TABLE, Endpoint
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import ControlRequest, StatusReply
from colonypick.services.common.bus import CallError, call, zenoh_config
from tests.conftest import ROOT, Router, colonypick_cmd, wait_for, wait_serving

IK_MODEL = ROOT / "services" / "ik" / "models" / "reference_arm" / "model.pt"
VISION_WEIGHTS = ROOT / "services" / "vision" / "weights" / "default.pt"

pytestmark = pytest.mark.skipif(
    not (IK_MODEL.exists() and VISION_WEIGHTS.exists())
    or shutil.which("avr-gcc") is None
    or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="needs the shipped IK model and U-Net weights, gcc-avr and simavr for the arm",
)

KEYS = Keys("local")

DERANDOMIZE = not os.environ.get("COLONYPICK_FUZZ_EXPLORE")
"""The same examples on every run, so a failure in CI reproduces anywhere (a random seed would find
new cases now and then, and fail a build that changed nothing). `COLONYPICK_FUZZ_EXPLORE=1` draws
new examples each run to explore; a failure then prints how to reproduce it."""
QUERYABLES = [e for e in TABLE if e.kind == "queryable"]

SEEDS: dict[str, dict[str, Any]] = {
    "vision/segment": {"dish_mode": "auto"},  # the fuzzer's small images have no dish
    "ik/solve": {"targets": [{"x": 0.15, "y": 0.0, "z": 0.05}]},
    "ik/fk": {"joints": {"base_yaw": 0.1}},
    "arm/move": {"joints": {"base_yaw": 0.05}, "timeout_s": 5.0},
    "arm/syringe": {"action": "aspirate", "volume_ul": 1.0, "timeout_s": 5.0},
    "arm/home": {"timeout_s": 10.0},
    "orchestrator/control": {"action": "pause"},
    "orchestrator/destinations": {"action": "show", "name": "dish-1"},
    "orchestrator/run": {"plate": "fuzz", "max_colonies": 1},
}
"""A valid request of each endpoint whose model has required fields (or whose defaults would be
a poor start); every other endpoint starts from its model's defaults."""

EXAMPLES = {"vision/segment": 40, "camera/capture": 20, "orchestrator/run": 25}
"""Examples per endpoint where one costs more (a segmentation, a render, a run to abort)."""
DEFAULT_EXAMPLES = 50
SLOW = {"arm/move": 30.0, "arm/syringe": 30.0, "arm/home": 30.0}
"""Seconds to wait for a reply where a valid request may wait for the arm to get there."""


def seed(row: Endpoint) -> dict[str, Any]:
    """The valid request `row`'s mutations start from (checked against its model)."""
    assert row.request is not None
    data = SEEDS.get(row.path, {})
    return row.request.model_validate(data).model_dump(mode="json", exclude_unset=True) or data


# strategies ---------------------------------------------------------------------------------------

NUMBERS = st.one_of(
    st.integers(),
    st.integers(min_value=-(10**40), max_value=10**40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(
        [0, -1, -0.0, 1e308, -1e308, 5e-324, 2**63, -(2**63), 2**64, math.nan, math.inf, -math.inf]
    ),
)
TEXT = st.one_of(
    st.text(max_size=40),
    st.sampled_from(
        [
            "",
            " ",
            "\x00",
            "\u202e",
            "🦠" * 50,
            "a" * 100_000,
            "base_yaw",
            "plate-1",
            "pause",
            "aspirate",
            "image/png",
            "required",
            "x" * 5000,
        ]
    ),
)
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, TEXT)
JUNK = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=10), inner, max_size=5)
    ),
    max_leaves=20,
)


def dumps(value: Any) -> bytes:
    """JSON as Python writes it: NaN and Infinity as bare tokens (not JSON, sent on purpose)."""
    return json.dumps(value, allow_nan=True).encode()


RAW = st.one_of(
    st.binary(max_size=300),  # mostly not UTF-8, never JSON
    st.builds(lambda b: b"{" + b + b"}", st.binary(max_size=50)),
    JUNK.map(dumps),
    st.sampled_from(
        [
            b"",
            b"{",
            b"null",
            b"[]",
            b"{}{}",
            b'{"a":1,"a":2}',
            b"\xff\xfe{}",
            b'{"\xc3\x28": 1}',
            b"[" * 50_000 + b"]" * 50_000,
            b'{"x": "' + b"y" * 1_000_000 + b'"}',
            b'{"x": 1e999999}',
            b'{"x": -Infinity}',
            b'{"x": NaN}',
        ]
    ),
)


@st.composite
def mutated(draw: st.DrawFn, row: Endpoint) -> bytes:
    """A valid request of `row` with one to three of its own fields broken (or an extra one)."""
    assert row.request is not None
    data = dict(seed(row))
    fields = list(row.request.model_fields)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["set", "set", "edge", "drop", "extra"]))
        if op == "extra" or not fields:
            data[draw(st.text(min_size=1, max_size=12))] = draw(JUNK)
            continue
        name = draw(st.sampled_from(fields))
        if op == "drop":
            data.pop(name, None)
        elif op == "edge":
            data[name] = draw(
                st.sampled_from(
                    [
                        None,
                        -1,
                        0,
                        1e308,
                        math.nan,
                        math.inf,
                        "",
                        "a" * 5000,
                        [],
                        {},
                        [data.get(name)],
                        {"k": data.get(name)},
                    ]
                )
            )
        else:
            data[name] = draw(JUNK)
    # inside a dict-valued field (joints, near): a known key set to junk
    for name, value in list(data.items()):
        if isinstance(value, dict) and value and draw(st.booleans()):
            key = draw(st.sampled_from(sorted(map(str, value))))
            data[name] = {**value, key: draw(SCALARS)}
    return dumps(data)


_URDF = (ROOT / "robots" / "reference_arm.urdf").read_text()
LIMITS: dict[str, tuple[float, float]] = {
    m.group(1): (float(m.group(2)), float(m.group(3)))
    for m in re.finditer(
        r'<joint name="([^"]+)" type="(?:revolute|prismatic)">.*?<limit[^>]*'
        r'lower="([^"]+)"[^>]*upper="([^"]+)"',
        _URDF,
        re.S,
    )
}
"""The reference arm's movable joints and their URDF limits [rad, m]."""
LINKS = re.findall(r'<link name="([^"]+)"', _URDF)
NAMES = sorted({*LIMITS, *LINKS})
"""The reference arm's joint and link names: keys of `joints` and `links` that mean something."""
KNOWN = st.one_of(
    *[st.sampled_from(sorted(LIMITS))] * 6, st.sampled_from(NAMES), st.text(max_size=8)
)
"""A joint name, mostly one the arm has."""

FIELD = {
    "timeout_s": st.floats(0.05, 3.0),  # a valid wait stays short, so a test never idles on one
    "duration_s": st.one_of(st.none(), st.floats(0.05, 1.0)),
}
"""Values a typed request's field takes where any valid value could keep the arm busy for long."""


def from_schema(schema: dict[str, Any], defs: dict[str, Any], name: str = "") -> st.SearchStrategy:
    """Values of the right JSON type for a JSON Schema (in range, or just past a bound)."""
    if "$ref" in schema:
        return from_schema(defs[schema["$ref"].rsplit("/", 1)[-1]], defs, name)
    if name in FIELD:
        return FIELD[name]
    if "anyOf" in schema:
        return st.one_of(*(from_schema(s, defs, name) for s in schema["anyOf"]))
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    kind = schema.get("type")
    lo = schema.get("minimum", schema.get("exclusiveMinimum"))
    hi = schema.get("maximum", schema.get("exclusiveMaximum"))
    edges = [v for b in (lo, hi) if b is not None for v in (b, b - 1, b + 1)]
    if kind == "number":
        inside = st.floats(lo if lo is not None else -10.0, hi if hi is not None else 10.0)
        return st.one_of(inside, st.sampled_from(edges or [0.0]), NUMBERS)
    if kind == "integer":
        inside = st.integers(
            int(lo) if lo is not None else -1000, int(hi) if hi is not None else 1000
        )
        return st.one_of(inside, st.sampled_from([int(e) for e in edges] or [0]))
    if kind == "boolean":
        return st.booleans()
    if kind == "null":
        return st.none()
    if kind == "string":
        return st.one_of(st.sampled_from(LINKS), st.sampled_from(NAMES), TEXT)
    if kind == "array":
        items = from_schema(schema.get("items", {}), defs, name)
        lo_n = schema.get("minItems", 0)
        return st.lists(items, min_size=lo_n, max_size=max(lo_n, 4))
    if kind == "object":
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        if props:
            required = set(schema.get("required", []))
            optional = {
                k: from_schema(v, defs, k)
                for k, v in props.items()
                if k not in required and k != "schema_version"
            }
            return st.fixed_dictionaries(
                {k: from_schema(props[k], defs, k) for k in required}, optional=optional
            )
        if isinstance(extra, dict):
            values = st.one_of(st.floats(-2.0, 2.0), from_schema(extra, defs))
            return st.dictionaries(
                KNOWN, values, min_size=schema.get("minProperties", 0), max_size=4
            )
        return st.dictionaries(st.text(max_size=8), SCALARS, max_size=3)
    return JUNK


def typed(row: Endpoint) -> st.SearchStrategy[bytes]:
    """Requests of `row` from its model's JSON Schema: right types, values in or near range."""
    assert row.request is not None
    schema = row.request.model_json_schema()
    return from_schema(schema, schema.get("$defs", {})).map(dumps)


def requests(row: Endpoint) -> st.SearchStrategy[bytes]:
    """What the fuzzer sends to `row`: arbitrary payloads, mutated, typed and valid requests."""
    valid = st.just(dumps(seed(row)))
    return st.one_of(RAW, mutated(row), typed(row), typed(row), valid)


def _png(width: int, height: int) -> bytes:
    import cv2
    import numpy as np

    img = np.full((height, width, 3), (40, 120, 200), np.uint8)
    cv2.circle(img, (width // 2, height // 2), max(2, min(width, height) // 8), (230, 230, 220), -1)
    return bytes(cv2.imencode(".png", img)[1].tobytes())


OK_IMAGE = st.builds(_png, st.integers(32, 160), st.integers(32, 120))
IMAGES = st.one_of(
    st.binary(min_size=1, max_size=400),
    OK_IMAGE,
    OK_IMAGE,
    st.sampled_from(["cut", "tiny", "tall"]).map(
        lambda k: {"cut": _png(96, 64)[:150], "tiny": _png(4, 4), "tall": _png(20, 5000)}[k]
    ),
)
"""Image payloads: random bytes, a small valid frame (often), a cut one, sides out of range."""


# the live station ---------------------------------------------------------------------------------


class Live:
    """The running services and one client session."""

    def __init__(self, router: Router, session: zenoh.Session, procs: dict[str, Any]) -> None:
        self.router = router
        self.session = session
        self.procs = procs
        self.slowest_refusal: dict[str, float] = {}
        """The longest an error reply took per endpoint [s] (a figure: `pytest -s` prints it)."""

    def ask(self, row: Endpoint, payload: bytes, image: bytes | None = None) -> Any:
        """Send one raw request to `row`; the reply model, or the `ErrorReply` it answered.

        Fails the test on silence, on a reply that is neither, and on a code outside
        `ERROR_CODES` or `internal`.
        """
        key = KEYS.endpoint(row.service, row.name)
        kwargs: dict[str, Any] = {"timeout": SLOW.get(row.path, 10.0)}
        if row.request_bytes:
            kwargs["payload"] = image if image is not None else b""
            kwargs["attachment"] = payload
        else:
            kwargs["payload"] = payload
        t0 = time.monotonic()
        replies = list(self.session.get(key, **kwargs))
        took = time.monotonic() - t0
        shown = payload[:200]
        assert replies, f"{row.path}: no reply in {took:.1f} s to {shown!r}"
        reply = replies[0]
        if reply.ok is not None:
            att = reply.ok.attachment
            body = (att if att is not None and row.reply_bytes else reply.ok.payload).to_bytes()
            try:
                return row.reply.model_validate_json(bytes(body))
            except ValidationError as exc:
                raise AssertionError(
                    f"{row.path}: a reply that is not a {row.reply.__name__} to {shown!r}: {exc}"
                ) from None
        assert reply.err is not None
        raw = bytes(reply.err.payload.to_bytes())
        try:
            err = ErrorReply.model_validate_json(raw)
        except ValidationError:
            raise AssertionError(
                f"{row.path}: an untyped error {raw[:200]!r} to {shown!r}"
            ) from None
        slowest = self.slowest_refusal
        slowest[row.path] = max(slowest.get(row.path, 0.0), took)
        assert err.code in ERROR_CODES
        assert err.code != "internal", f"{row.path}: internal for {shown!r}: {err.message}"
        return err

    def status(self) -> StatusReply | None:
        try:
            return call(self.session, KEYS.orchestrator_status, Empty(), StatusReply, 2.0)
        except Exception:
            return None

    def abort_run(self, wait_s: float = 0.0) -> None:
        """Abort the orchestrator's run (if any); with `wait_s`, wait until it has ended."""
        with contextlib.suppress(CallError):  # nothing to abort
            call(
                self.session,
                KEYS.orchestrator_control,
                ControlRequest(action="abort"),
                StatusReply,
                5.0,
            )
        if wait_s:
            assert wait_for(
                lambda: (s := self.status()) is not None and s.state in ("IDLE", "DONE", "FAULT"),
                timeout=wait_s,
            ), self.status()


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    """camera (sim), vision, ik, arm (sim) and orchestrator on one loopback router."""
    from colonypick.services.arm.simavr import build
    from colonypick.sim.scene import load_scene
    from colonypick.stack.demo import station_config

    tmp = tmp_path_factory.mktemp("fuzz")
    build(with_sim=True)
    cfg = station_config(load_scene(), None, tmp, str(tmp / "runs"))
    cfg["vision"] = {"threads": 1}
    cfg_path = tmp / "station.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    router = Router()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs: dict[str, Any] = {}
    logs: dict[str, Any] = {}
    session = None
    try:
        for name in ("camera", "vision", "ik", "arm", "orchestrator"):
            argv = ["serve", name, "--connect", router.endpoint, "--config", str(cfg_path)]
            if name in ("camera", "arm"):
                argv.append("--sim")
            logs[name] = open(tmp / f"{name}.log", "w")  # noqa: SIM115
            procs[name] = subprocess.Popen(
                colonypick_cmd(*argv), cwd=tmp, env=env, stdout=logs[name], stderr=subprocess.STDOUT
            )
        session = zenoh.open(zenoh_config(router.client_config()))
        for name in procs:
            wait_serving(session, "local", name, timeout=120)
        yield Live(router, session, procs)
    finally:
        for p in procs.values():
            p.terminate()
        for name, p in procs.items():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
            logs[name].close()
        if session is not None:
            session.close()
        router.close()
    for name in procs:  # nothing logged a handler that crashed on bad input
        text = (tmp / f"{name}.log").read_text()
        assert "handler of" not in text, f"{name}:\n{text[-3000:]}"


def _settings(row: Endpoint) -> settings:
    return settings(
        max_examples=EXAMPLES.get(row.path, DEFAULT_EXAMPLES),
        deadline=None,  # a live service's latency is not the property
        derandomize=DERANDOMIZE,
        print_blob=True,
        database=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.function_scoped_fixture,
        ],
    )


@pytest.mark.parametrize("row", QUERYABLES, ids=[e.path for e in QUERYABLES])
def test_every_reply_to_any_request_is_the_reply_model_or_a_typed_error(
    live: Live, row: Endpoint
) -> None:
    counts = {"reply": 0, "error": 0}

    @_settings(row)
    @given(data=st.data())
    def fuzz(data: st.DataObject) -> None:
        header = st.one_of(requests(row), st.just(dumps(seed(row))))  # the image's turn, too
        payload = data.draw(header if row.request_bytes else requests(row), label="request")
        image = data.draw(IMAGES, label="image") if row.request_bytes else None
        out = live.ask(row, payload, image)
        counts["error" if isinstance(out, ErrorReply) else "reply"] += 1
        if isinstance(out, ErrorReply):
            counts[out.code] = counts.get(out.code, 0) + 1
            if os.environ.get("FUZZ_SHOW"):
                print(row.path, payload[:100], out.message[:100])
        if row.path == "orchestrator/run" and not isinstance(out, ErrorReply):
            live.abort_run()  # accepted: never let it move for long

    try:
        fuzz()
    finally:
        if row.service == "orchestrator":
            live.abort_run(wait_s=60.0)
    slowest_ms = 1000 * live.slowest_refusal.get(row.path, 0.0)
    print(f"\n{row.path}: {counts}, slowest refusal {slowest_ms:.1f} ms")
    assert counts["error"] > 0  # bad input was refused, not accepted
    # the service is alive and answers its info
    info = live.ask(next(e for e in TABLE if e.service == row.service and e.name == "info"), b"{}")
    assert not isinstance(info, ErrorReply) and info.service == row.service
    assert live.procs[row.service].poll() is None


def test_the_valid_seeds_are_valid_requests() -> None:
    """Each endpoint's starting request is one its model accepts (so mutations start valid)."""
    for row in QUERYABLES:
        assert row.request is not None
        row.request.model_validate_json(dumps(seed(row)))
        assert isinstance(row.request.model_validate(seed(row)), BaseModel)


OUTSIDE = st.one_of(
    st.sampled_from([1e308, -1e308, math.inf, -math.inf, math.nan, 1e6]),
    st.floats(2.0, 1e300),
    st.floats(-1e300, -2.0),
)
"""A joint value outside every joint's URDF limits (all lie within [-2, 2] rad or m)."""


@pytest.mark.parametrize("path", ["ik/fk", "arm/move"])
@settings(
    max_examples=25,
    deadline=None,
    derandomize=DERANDOMIZE,
    print_blob=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(joint=st.sampled_from(sorted(LIMITS)), value=OUTSIDE)
def test_a_joint_outside_its_urdf_limits_is_refused(
    live: Live, path: str, joint: str, value: float
) -> None:
    """`ik/fk` as `arm/move`: a joint beyond its URDF limits (or not finite) is a typed error."""
    assert all(-2.0 < lo <= hi < 2.0 for lo, hi in LIMITS.values())
    row = next(e for e in TABLE if e.path == path)
    out = live.ask(row, dumps({"joints": {joint: value}}))
    assert isinstance(out, ErrorReply), f"{path} {joint}={value!r} answered {out!r}"[:300]
    assert out.code in ("out_of_limits", "invalid_request")


def _sized_fields(row: Endpoint) -> list[tuple[str, str]]:
    """(field, "string" | "array") for each top-level free-text string or list of `row`'s model."""
    assert row.request is not None
    out = []
    for name, prop in row.request.model_json_schema().get("properties", {}).items():
        kinds = {p.get("type") for p in prop.get("anyOf", [prop]) if "enum" not in p}
        out += [(name, k) for k in ("string", "array") if k in kinds]
    return out


SIZED = [(row, f, k) for row in QUERYABLES for f, k in _sized_fields(row)]


@pytest.mark.parametrize(
    ("row", "field", "kind"), SIZED, ids=[f"{r.path}.{f}" for r, f, _ in SIZED]
)
def test_a_huge_string_or_list_in_any_field_is_refused(
    live: Live, row: Endpoint, field: str, kind: str
) -> None:
    """Every string and list of a request has a maximum length: 100,000 is past every one."""
    data = dict(seed(row))
    if kind == "string":
        data[field] = "p" * 100_000
    else:
        item = (data.get(field) or ["base_yaw"])[0]
        data[field] = [item] * 100_000
    try:
        out = live.ask(row, dumps(data), _png(96, 64) if row.request_bytes else None)
    finally:
        if row.service == "orchestrator":
            live.abort_run(wait_s=60.0)
    assert isinstance(out, ErrorReply), f"{row.path}: {field} of 100,000 was accepted"
    assert out.code == "invalid_request", out
