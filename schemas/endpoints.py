"""The one table of colonypick's endpoints: who serves what, and which models travel on it.

Each row names a service, an endpoint, whether it is a queryable (asked with `call`) or a
publisher (a stream), the request model and the reply (or sample) model. `Keys`, the registry used
for JSON Schema export, the list of services and the request types `Service.answer` validates all
come from this table (docs/architecture.md, Keys), so adding an endpoint is one row here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel

from colonypick.schemas import arm, camera, ik, orchestrator, vision
from colonypick.schemas.common import Empty, ServiceInfo

Kind = Literal["queryable", "publisher"]


@dataclass(frozen=True)
class Endpoint:
    """One endpoint of the contract.

    Attributes:
        service: the service that serves or publishes it (`camera`, `vision`, ...).
        name: the endpoint within the service (`capture`, `state`, ...).
        kind: `queryable` (request and reply) or `publisher` (samples, no request).
        request: the request model; None for a publisher.
        reply: the reply model of a queryable, the sample model of a publisher.
        request_bytes: the request carries raw bytes (an image) with its JSON header.
        reply_bytes: the reply or sample may carry raw bytes (an image) with its JSON header.
    """

    service: str
    name: str
    kind: Kind
    request: type[BaseModel] | None
    reply: type[BaseModel]
    request_bytes: bool = False
    reply_bytes: bool = False

    def __post_init__(self) -> None:
        """Refuse a row whose kind and request disagree."""
        if (self.kind == "publisher") != (self.request is None):
            raise ValueError(f"{self.path}: a publisher has no request, a queryable has one")

    @property
    def path(self) -> str:
        """`<service>/<endpoint>`, the key without its `colonypick/<station>/` prefix."""
        return f"{self.service}/{self.name}"

    @property
    def attr(self) -> str:
        """The `Keys` attribute of this endpoint, `<service>_<endpoint>` (e.g. `arm_move`)."""
        return f"{self.service}_{self.name}"


def _q(
    service: str,
    name: str,
    request: type[BaseModel],
    reply: type[BaseModel],
    *,
    request_bytes: bool = False,
    reply_bytes: bool = False,
) -> Endpoint:
    return Endpoint(service, name, "queryable", request, reply, request_bytes, reply_bytes)


def _pub(service: str, name: str, sample: type[BaseModel], *, reply_bytes: bool = False
         ) -> Endpoint:
    return Endpoint(service, name, "publisher", None, sample, reply_bytes=reply_bytes)


def _info(service: str) -> Endpoint:
    return _q(service, "info", Empty, ServiceInfo)


TABLE: tuple[Endpoint, ...] = (
    _q("camera", "capture", camera.CaptureRequest, camera.FrameHeader, reply_bytes=True),
    _pub("camera", "preview", camera.FrameHeader, reply_bytes=True),
    _info("camera"),
    _q("vision", "segment", vision.SegmentRequest, vision.SegmentReply, request_bytes=True,
       reply_bytes=True),
    _info("vision"),
    _q("ik", "solve", ik.SolveRequest, ik.SolveReply),
    _q("ik", "fk", ik.FKRequest, ik.FKReply),
    _info("ik"),
    _q("arm", "move", arm.MoveRequest, arm.MoveReply),
    _q("arm", "syringe", arm.SyringeRequest, arm.SyringeReply),
    _q("arm", "home", arm.HomeRequest, arm.JointsReply),
    _q("arm", "stop", arm.StopRequest, arm.JointsReply),
    _pub("arm", "state", arm.ArmState),
    _info("arm"),
    _q("orchestrator", "run", orchestrator.RunRequest, orchestrator.RunReply),
    _q("orchestrator", "control", orchestrator.ControlRequest, orchestrator.StatusReply),
    _q("orchestrator", "status", Empty, orchestrator.StatusReply),
    _q("orchestrator", "destinations", orchestrator.DestinationsRequest,
       orchestrator.DestinationsReply),
    _pub("orchestrator", "events", orchestrator.Event),
    _info("orchestrator"),
)
"""Every endpoint, grouped by service in the order the services start."""

SERVICES: tuple[str, ...] = tuple(dict.fromkeys(e.service for e in TABLE))
"""The services of a station: camera, vision, ik, arm, orchestrator."""

_BY_PATH: dict[str, Endpoint] = {e.path: e for e in TABLE}


def lookup(service: str, name: str) -> Endpoint:
    """The row of `<service>/<name>`.

    Raises:
        KeyError: no such endpoint (the message lists the service's endpoints).
    """
    try:
        return _BY_PATH[f"{service}/{name}"]
    except KeyError:
        known = [e.name for e in TABLE if e.service == service]
        raise KeyError(
            f"no endpoint {service}/{name} in the contract; {service} has {known}"
        ) from None


def of_service(service: str) -> tuple[Endpoint, ...]:
    """The rows of one service, in table order."""
    return tuple(e for e in TABLE if e.service == service)
