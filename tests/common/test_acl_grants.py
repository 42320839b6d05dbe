"""Exactly what each role may ask in the router's ACL, written out by hand, not from the grants.

tests/common/test_secure.py checks the ACL's shape against the endpoint table and that only the
orchestrator and the operator move the arm; this file spells out, per role, the whole set of
queryables it may call and the rules that let a call through (query in, reply out), so a grant
that widens, such as every identity reaching the camera and ik or arm/home, fails here.
"""

from __future__ import annotations

import pytest

from colonypick import secure
from colonypick.schemas.endpoints import TABLE

INFO = {"camera/info", "vision/info", "ik/info", "arm/info", "orchestrator/info"}
EVERYONE = INFO | {"arm/stop", "orchestrator/status"}
DEVICES = {"camera/capture", "vision/segment", "ik/solve", "ik/fk", "arm/move", "arm/syringe",
           "arm/home"}
EXPECTED_CALLS = {
    "orchestrator": EVERYONE | DEVICES,
    "camera": EVERYONE | {"ik/fk"},
    "vision": EVERYONE,
    "ik": EVERYONE,
    "arm": EVERYONE,
    "operator": {e.path for e in TABLE if e.kind == "queryable"},
    "view": EVERYONE | {"orchestrator/run", "orchestrator/control"},
}


def _keys(ac: dict, role: str, flow: str, message: str) -> set[str]:
    rules = {r["id"]: r for r in ac["rules"]}
    (policy,) = [p for p in ac["policies"] if p["id"] == f"{role}@local"]
    out: set[str] = set()
    for rid in policy["rules"]:
        r = rules[rid]
        if flow in r["flows"] and message in r["messages"]:
            out |= {k.removeprefix("colonypick/local/") for k in r["key_exprs"]}
    return out


@pytest.mark.parametrize("role", sorted(EXPECTED_CALLS))
def test_each_role_may_call_exactly_its_queryables(role: str) -> None:
    ac = secure.acl({n: n for n in secure.ROLES})
    assert _keys(ac, role, "ingress", "query") == EXPECTED_CALLS[role]
    assert _keys(ac, role, "egress", "reply") == EXPECTED_CALLS[role]  # and hears the answers
    assert set(secure.grants(role).calls) == EXPECTED_CALLS[role]


def test_no_service_but_the_orchestrator_reaches_the_arms_motion_the_camera_or_ik() -> None:
    ac = secure.acl({n: n for n in secure.ROLES})
    guarded = {"arm/move", "arm/syringe", "arm/home", "camera/capture", "ik/solve"}
    for role in ("camera", "vision", "ik", "arm", "view"):
        assert not _keys(ac, role, "ingress", "query") & guarded, role
    assert secure.grants(None).calls == () and secure.grants("router").calls == ()


PUBLISHERS = {e.path for e in TABLE if e.kind == "publisher"}
EXPECTED_STREAMS = {  # role: (publishes, subscribes)
    "orchestrator": ({"orchestrator/events"}, {"arm/state"}),
    "camera": ({"camera/preview"}, {"arm/state"}),
    "vision": (set(), set()),
    "ik": (set(), set()),
    "arm": ({"arm/state"}, set()),
    "operator": (set(), PUBLISHERS),
    "view": (set(), {"camera/preview", "orchestrator/events"}),
}


@pytest.mark.parametrize("role", sorted(EXPECTED_STREAMS))
def test_each_role_publishes_and_hears_exactly_its_streams(role: str) -> None:
    ac = secure.acl({n: n for n in secure.ROLES})
    publishes, subscribes = EXPECTED_STREAMS[role]
    assert _keys(ac, role, "ingress", "put") == publishes
    assert _keys(ac, role, "ingress", "declare_subscriber") == subscribes
    assert _keys(ac, role, "egress", "put") == subscribes  # only what it subscribed to reaches it
    g = secure.grants(role)
    assert (set(g.publishes), set(g.subscribes)) == (publishes, subscribes)
