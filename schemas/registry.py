"""Which models each endpoint takes and answers: the map used for JSON Schema export and docs.

Built from the endpoint table (`colonypick.schemas.endpoints`), never written by hand.
"""

from __future__ import annotations

from pydantic import BaseModel

from colonypick.schemas import arm, camera, ik, vision
from colonypick.schemas.common import ErrorReply
from colonypick.schemas.endpoints import TABLE

ENDPOINTS: dict[str, tuple[type[BaseModel] | None, type[BaseModel] | None]] = {
    e.path: (e.request, e.reply) for e in TABLE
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
