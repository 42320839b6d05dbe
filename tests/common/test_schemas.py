"""The message contract: JSON round trips, JSON Schema agreement, units and frames enforced."""

from __future__ import annotations

import json
import math

import jsonschema
import pytest
from pydantic import BaseModel, ValidationError

from colonypick.schemas import arm, ik, vision
from colonypick.schemas.common import Point3
from colonypick.schemas.keys import Keys, check_station, parse_alive
from colonypick.schemas.registry import ENDPOINTS, all_models


def _example(model: type[BaseModel]) -> BaseModel | None:
    examples: dict[str, BaseModel] = {
        "SolveRequest": ik.SolveRequest(targets=[Point3(x=0.2, y=0, z=0.01)]),
        "MoveRequest": arm.MoveRequest(joints={"base_yaw": 0.1}),
        "SyringeRequest": arm.SyringeRequest(action="aspirate", volume_ul=5),
        "FKRequest": ik.FKRequest(joints={"base_yaw": 0.0}),
    }
    if model.__name__ in examples:
        return examples[model.__name__]
    try:
        return model()
    except ValidationError:
        return None


@pytest.mark.parametrize("name", sorted(all_models()))
def test_every_model_round_trips_through_json_and_matches_its_schema(name):
    model = all_models()[name]
    schema = model.model_json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    for field in model.model_fields.values():
        assert field.description, f"{name} has a field without a description"
    inst = _example(model)
    if inst is not None:
        data = json.loads(inst.model_dump_json())
        jsonschema.validate(data, schema)
        assert model.model_validate_json(inst.model_dump_json()) == inst


def test_every_endpoint_of_the_design_has_messages():
    for ep in [
        "camera/capture",
        "vision/segment",
        "ik/solve",
        "ik/fk",
        "arm/move",
        "arm/syringe",
        "arm/home",
        "arm/stop",
        "arm/state",
        "orchestrator/run",
        "orchestrator/control",
        "orchestrator/status",
        "orchestrator/events",
    ]:
        assert ep in ENDPOINTS


def test_nan_and_infinity_are_refused():
    with pytest.raises(ValidationError):
        Point3(x=math.nan, y=0, z=0)
    with pytest.raises(ValidationError):
        arm.MoveRequest(joints={"base_yaw": math.inf})
    with pytest.raises(ValidationError):
        arm.MoveRequest.model_validate_json('{"joints": {"base_yaw": NaN}}')


def test_ik_targets_must_say_they_are_in_the_base_frame():
    with pytest.raises(ValidationError, match="base"):
        ik.SolveRequest(targets=[Point3(x=0, y=0, z=0.1, frame="camera")])


def test_a_segment_request_refuses_unknown_strategies_and_fields():
    with pytest.raises(ValidationError):
        vision.SegmentRequest.model_validate({"strategy": "random"})
    with pytest.raises(ValidationError):
        vision.SegmentRequest.model_validate({"stratgy": "centroid"})


def test_keys_are_built_from_the_station():
    k = Keys("bench-2")
    assert k.ik_solve == "colonypick/bench-2/ik/solve"
    assert k.alive("arm") == "colonypick/bench-2/alive/arm"
    assert parse_alive(k.alive("arm")) == ("bench-2", "arm")
    assert Keys("*").vision_segment == "colonypick/*/vision/segment"
    with pytest.raises(ValueError):
        check_station("Bench/1")
