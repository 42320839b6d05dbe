"""Bounded inputs: every string, list and map of the contract has a maximum, numbers a range.

The walk below goes through every model of the endpoint table (and the registry's extra models),
into nested models, list items and dict keys, so a field added without a bound fails here. Then
the bounds over a real bus: a 100,000-character plate name is `invalid_request` before any handler
runs, and `ik/fk` of `base_yaw = 1e308` is `out_of_limits` from a live ik service, with the same
words and details `arm/move`'s joint map gives (one shared check).
"""

from __future__ import annotations

import json
import math
import types
from collections.abc import Iterator
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types as at
import pytest
import zenoh
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from colonypick.schemas import arm, camera, ik, orchestrator, vision
from colonypick.schemas.common import (
    MAX_JOINTS,
    MAX_LABEL_LEN,
    MAX_NAME_LEN,
    MAX_POINTS,
    MAX_TEXT_LEN,
    MAX_VOLUME_UL,
    ErrorReply,
    PixelPoint,
    Point3,
)
from colonypick.schemas.endpoints import TABLE
from colonypick.schemas.keys import Keys
from colonypick.schemas.registry import EXTRA_MODELS
from colonypick.services.common.bus import RemoteError, call
from colonypick.services.common.service import Service

KEYS = Keys("local")


# ------------------------------------------------------------------------ the schema walk


def _constraints(meta: list[Any]) -> Iterator[Any]:
    for m in meta:
        if isinstance(m, FieldInfo):
            yield from _constraints(m.metadata)
        else:
            yield m


def _unbounded(tp: Any, meta: list[Any], where: str, seen: set[type]) -> list[str]:
    """Paths of every str, list or dict inside `tp` without a maximum length."""
    origin = get_origin(tp)
    if origin is Annotated:
        base, *extra = get_args(tp)
        return _unbounded(base, [*meta, *extra], where, seen)
    if origin in (Union, types.UnionType):
        return [p for a in get_args(tp) for p in _unbounded(a, meta, where, seen)]
    if tp is type(None) or origin is Literal:
        return []
    out: list[str] = []
    if (tp in (str, list, dict) or origin in (list, dict)) and not any(
        isinstance(c, at.MaxLen) for c in _constraints(meta)
    ):
        out.append(where)
    if origin is dict:
        key, value = get_args(tp)
        out += _unbounded(key, [], f"{where}{{key}}", seen)
        out += _unbounded(value, [], f"{where}{{value}}", seen)
    elif origin in (list, tuple):
        for a in get_args(tp):
            if a is not Ellipsis:
                out += _unbounded(a, [], f"{where}[]", seen)
    elif isinstance(tp, type) and issubclass(tp, BaseModel) and tp not in seen:
        seen.add(tp)
        for name, f in tp.model_fields.items():
            out += _unbounded(f.annotation, list(f.metadata), f"{tp.__name__}.{name}", seen)
    return out


def _table_models() -> list[type[BaseModel]]:
    models: list[type[BaseModel]] = []
    for e in TABLE:
        models += [m for m in (e.request, e.reply) if m is not None]
    return [*models, *EXTRA_MODELS]


def test_the_walk_finds_an_unbounded_field() -> None:
    class Loose(BaseModel):
        name: str
        tags: list[Annotated[str, FieldInfo(max_length=3)]]
        joints: dict[str, float]

    assert _unbounded(Loose, [], "Loose", set()) == ["Loose.name", "Loose.tags", "Loose.joints",
                                                     "Loose.joints{key}"]


def test_every_string_list_and_map_of_every_model_in_the_table_has_a_maximum() -> None:
    seen: set[type] = set()
    gaps = [p for m in _table_models() for p in _unbounded(m, [], m.__name__, seen)]
    assert not gaps, f"fields without a maximum length: {gaps}"
    # the walk went into the nested models too
    assert {ik.IKResult, ik.IKSolution, vision.Colony, camera.CameraIntrinsics,
            orchestrator.UsedWell, Point3, PixelPoint} <= seen


def test_the_json_schema_export_shows_the_bounds() -> None:
    run = orchestrator.RunRequest.model_json_schema()
    assert run["properties"]["plate"]["maxLength"] == MAX_LABEL_LEN
    solve = ik.SolveRequest.model_json_schema()
    assert solve["properties"]["targets"]["maxItems"] == MAX_POINTS
    move = arm.MoveRequest.model_json_schema()["properties"]["joints"]
    assert move["maxProperties"] == MAX_JOINTS
    assert move["propertyNames"]["maxLength"] == MAX_NAME_LEN
    syringe = arm.SyringeRequest.model_json_schema()["properties"]["volume_ul"]
    assert syringe["exclusiveMinimum"] == 0 and syringe["maximum"] == MAX_VOLUME_UL
    err = ErrorReply.model_json_schema()["properties"]["message"]
    assert err["maxLength"] == MAX_TEXT_LEN


@pytest.mark.parametrize(
    ("model", "data"),
    [
        (orchestrator.RunRequest, {"plate": "p" * 100_000}),
        (orchestrator.RunRequest, {"plate": ""}),
        (orchestrator.RunRequest, {"max_colonies": 10**30}),
        (arm.SyringeRequest, {"action": "aspirate", "volume_ul": -5}),
        (arm.SyringeRequest, {"action": "aspirate", "volume_ul": 1e308}),
        (arm.MoveRequest, {"joints": {"base_yaw": 0.0}, "timeout_s": 1e9}),
        (arm.MoveRequest, {"joints": {"base_yaw": 0.0}, "duration_s": -1}),
        (arm.MoveRequest, {"joints": {"j" * 65: 0.0}}),
        (arm.MoveRequest, {"joints": {f"j{i}": 0.0 for i in range(MAX_JOINTS + 1)}}),
        (arm.HomeRequest, {"timeout_s": 1e308}),
        (ik.SolveRequest, {"targets": [{"x": 1e6, "y": 0, "z": 0}]}),
        (ik.SolveRequest, {"targets": [{"x": 0.2, "y": 0, "z": 0.1}] * (MAX_POINTS + 1)}),
        (ik.SolveRequest, {"targets": [{"x": 0.2, "y": 0, "z": 0.1}], "tolerance_m": 1e9}),
        (ik.FKRequest, {"joints": {}, "links": ["l" * 65]}),
        (vision.SegmentRequest, {"min_area_px": 1e308}),
        (vision.SegmentRequest, {"schema_version": "1" * 1000}),
        (camera.CaptureRequest, {"jpeg_quality": 10**20}),
        (orchestrator.DestinationsRequest, {"action": "show", "name": "d" * 65}),
    ],
)
def test_requests_past_a_bound_are_refused(model: type[BaseModel], data: dict[str, Any]) -> None:
    with pytest.raises(ValidationError):
        model.model_validate_json(json.dumps(data))


@pytest.mark.parametrize(
    "text",
    ['{"joints": {"base_yaw": NaN}}', '{"joints": {"base_yaw": Infinity}}',
     '{"joints": {"base_yaw": 1e999}}'],
)
def test_nan_and_infinity_are_refused_by_every_model_not_only_by_validators(text: str) -> None:
    with pytest.raises(ValidationError, match="finite"):
        ik.FKRequest.model_validate_json(text)
    with pytest.raises(ValidationError, match="finite"):
        vision.SegmentRequest.model_validate_json('{"threshold": NaN}')


def test_legitimate_requests_still_validate() -> None:
    orchestrator.RunRequest(plate="p" * MAX_NAME_LEN, destination="plate-1", max_colonies=96)
    arm.SyringeRequest(action="aspirate", volume_ul=1000.0, timeout_s=40.0)
    arm.MoveRequest(joints={"base_yaw": 0.1, "shoulder_pitch": -1.2}, duration_s=2.0)
    ik.SolveRequest(targets=[Point3(x=0.2, y=0.0, z=0.01)] * 4, near={"base_yaw": 0.0})
    vision.SegmentRequest(min_area_px=12, max_area_px=5e4, isolation_px=6)
    camera.FrameHeader(seq=1, stamp=1.7e9, width=4096, height=3072, encoding="image/png",
                       source="sim", camera_pose=[[1.0, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0.3],
                                                   [0, 0, 0, 1]])


def test_a_reply_with_a_long_message_is_cut_not_failed() -> None:
    err = ErrorReply(code="invalid_request", message="x" * (10 * MAX_TEXT_LEN))
    assert len(err.message) == MAX_TEXT_LEN and err.message.endswith("...")


# ----------------------------------------------------------------------------- over the bus


def test_a_100000_character_plate_name_is_invalid_request_before_the_handler(
    session: zenoh.Session,
) -> None:
    calls: list[orchestrator.RunRequest] = []

    def run(req: orchestrator.RunRequest) -> orchestrator.RunReply:
        calls.append(req)
        return orchestrator.RunReply(run_id="r1", state="HOVER")

    svc = Service("orchestrator", session, "local")
    svc.answer("run", run)
    try:
        # built without validation, as a client that ignores the schema would send it
        bad = orchestrator.RunRequest.model_construct(plate="p" * 100_000)
        with pytest.raises(RemoteError) as ei:
            call(session, KEYS.orchestrator_run, bad, orchestrator.RunReply, timeout_s=10)
        assert ei.value.code == "invalid_request"
        assert "plate" in ei.value.error.message
        assert calls == []  # nothing started
        ok = call(session, KEYS.orchestrator_run, orchestrator.RunRequest(plate="plate-7"),
                  orchestrator.RunReply, timeout_s=10)
        assert ok.run_id == "r1" and [c.plate for c in calls] == ["plate-7"]
    finally:
        svc.close()


@pytest.fixture
def ik_service(session: zenoh.Session) -> Iterator[Any]:
    """The ik service's own setup (the shipped reference model) on the test's router."""
    from colonypick.services.ik.config import IKConfig
    from colonypick.services.ik.service import setup

    svc = Service("ik", session, "local")
    handlers = setup(svc, IKConfig())
    try:
        yield handlers
    finally:
        svc.close()


def test_fk_of_base_yaw_1e308_is_out_of_limits_as_arm_move_answers_it(
    session: zenoh.Session, ik_service: Any
) -> None:
    from colonypick.services.arm.jointmap import JointMap, JointMapError

    with pytest.raises(RemoteError) as ei:
        call(session, KEYS.ik_fk, ik.FKRequest(joints={"base_yaw": 1e308}), ik.FKReply,
             timeout_s=10)
    err = ei.value.error
    assert err.code == "out_of_limits"
    assert err.details is not None
    assert err.details["joint"] == "base_yaw" and err.details["value"] == 1e308
    lower, upper = err.details["lower"], err.details["upper"]
    assert lower < 0 < upper and math.isfinite(lower) and math.isfinite(upper)
    # the arm's joint map refuses the same value with the same check and the same words
    with pytest.raises(JointMapError) as arm_err:
        JointMap.load().check({"base_yaw": 1e308})
    assert arm_err.value.code == "out_of_limits"
    assert str(arm_err.value).split(" outside")[0] == err.message.split(" outside")[0]
    # inside the limits, and just past them within the rounding slack, fk answers
    fk = call(session, KEYS.ik_fk, ik.FKRequest(joints={"base_yaw": upper + 5e-5}), ik.FKReply,
              timeout_s=10)
    assert "syringe_tip" in fk.poses
    with pytest.raises(RemoteError) as ei:
        call(session, KEYS.ik_fk, ik.FKRequest(joints={"elbow_pitch": 4.0}), ik.FKReply,
             timeout_s=10)
    assert ei.value.code == "out_of_limits" and ei.value.error.details["joint"] == "elbow_pitch"


def test_solve_near_a_little_past_a_limit_is_clipped_and_far_past_is_out_of_limits(
    session: zenoh.Session, ik_service: Any
) -> None:
    """`near` is a preference: a hint just past a limit (a calibrated home outside the URDF) is
    clipped and the target solved within the limits; 1e308 is no joint value and is refused."""
    with pytest.raises(RemoteError) as limits:  # the URDF's limits, as ik/fk names them
        call(session, KEYS.ik_fk, ik.FKRequest(joints={"base_yaw": 1e308}), ik.FKReply,
             timeout_s=10)
    hi = limits.value.error.details["upper"]
    near = {"base_yaw": hi + 0.1, "shoulder_pitch": 0.0, "elbow_pitch": 0.0, "wrist_pitch": 0.0}
    req = ik.SolveRequest(targets=[Point3(x=0.2, y=0.0, z=0.05)], near=near)
    rep = call(session, KEYS.ik_solve, req, ik.SolveReply, timeout_s=30)
    sol = rep.results[0].solution
    assert sol is not None
    fk = call(session, KEYS.ik_fk, ik.FKRequest(joints=sol.joints), ik.FKReply, timeout_s=10)
    assert fk.poses  # the solution is within the URDF limits: ik/fk accepts it
    far = ik.SolveRequest(targets=req.targets, near={**near, "base_yaw": 1e308})
    with pytest.raises(RemoteError) as ei:
        call(session, KEYS.ik_solve, far, ik.SolveReply, timeout_s=30)
    assert ei.value.code == "out_of_limits" and ei.value.error.details["joint"] == "base_yaw"
