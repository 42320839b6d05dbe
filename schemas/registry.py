"""Which models each endpoint takes and answers: the map used for JSON Schema export and docs."""

from __future__ import annotations

from pydantic import BaseModel

from colonypick.schemas import arm, camera, ik, orchestrator, vision
from colonypick.schemas.common import Empty, ErrorReply, ServiceInfo

ENDPOINTS: dict[str, tuple[type[BaseModel] | None, type[BaseModel] | None]] = {
    "camera/capture": (camera.CaptureRequest, camera.FrameHeader),
    "camera/preview": (None, camera.FrameHeader),
    "vision/segment": (vision.SegmentRequest, vision.SegmentReply),
    "vision/info": (Empty, ServiceInfo),
    "ik/solve": (ik.SolveRequest, ik.SolveReply),
    "ik/fk": (ik.FKRequest, ik.FKReply),
    "ik/info": (Empty, ServiceInfo),
    "arm/move": (arm.MoveRequest, arm.MoveReply),
    "arm/syringe": (arm.SyringeRequest, arm.SyringeReply),
    "arm/home": (arm.HomeRequest, arm.JointsReply),
    "arm/stop": (arm.StopRequest, arm.JointsReply),
    "arm/state": (None, arm.ArmState),
    "arm/info": (Empty, ServiceInfo),
    "orchestrator/run": (orchestrator.RunRequest, orchestrator.RunReply),
    "orchestrator/control": (orchestrator.ControlRequest, orchestrator.StatusReply),
    "orchestrator/status": (Empty, orchestrator.StatusReply),
    "orchestrator/events": (None, orchestrator.Event),
    "orchestrator/info": (Empty, ServiceInfo),
    "camera/info": (Empty, ServiceInfo),
}
"""`<service>/<endpoint>` -> (request model or None for a publisher, reply / sample model)."""

EXTRA_MODELS: tuple[type[BaseModel], ...] = (
    ErrorReply,
    camera.CameraIntrinsics,
    vision.Colony,
    ik.IKInfo,
    arm.ArmInfo,
)


def all_models() -> dict[str, type[BaseModel]]:
    """Every message model by class name."""
    out: dict[str, type[BaseModel]] = {}
    for req, rep in ENDPOINTS.values():
        for m in (req, rep):
            if m is not None:
                out[m.__name__] = m
    for m in EXTRA_MODELS:
        out[m.__name__] = m
    return out
