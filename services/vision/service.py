"""`colonypick serve vision`: answers `vision/segment` and `vision/info`.

`vision/segment`: the image (PNG/JPEG bytes) in the payload, a `SegmentRequest` JSON in the
attachment; the reply is a `SegmentReply` (and, with `return_mask`, the uint16 instance label PNG
as the payload with the reply JSON in the attachment). Every failure is a typed error and the
service keeps serving: empty or undecodable bytes, a grey or 16-bit image, a side outside
[min_side_px, max_side_px] -> `invalid_request`; no dish when `dish_mode` is `required` ->
`invalid_request` with details.reason = "no_dish". A dish without colonies is a normal reply with
an empty list.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from colonypick.schemas.common import Empty, PixelPoint
from colonypick.schemas.keys import Keys
from colonypick.schemas.vision import (
    Colony,
    ColonyFeatures,
    Dish,
    SegmentReply,
    SegmentRequest,
    SegmentTiming,
)
from colonypick.services.common.args import bus_overrides
from colonypick.services.common.bus import ServiceError
from colonypick.services.common.config import load_config
from colonypick.services.common.service import Service, run_service
from colonypick.services.vision.config import VisionConfig

logger = logging.getLogger(__name__)


def to_reply(seg: Any, width: int, height: int, model_name: str, decode_ms: float
             ) -> SegmentReply:
    """A `SegmentReply` from an `inference.Segmentation` of a (width x height) image."""
    cols = [
        Colony(
            id=c.id,
            centroid=PixelPoint(u=c.centroid[0], v=c.centroid[1]),
            pick=PixelPoint(u=c.pick[0], v=c.pick[1]),
            area_px=c.area_px,
            bbox=c.bbox,
            circularity=c.circularity,
            mean_rgb=c.mean_rgb,
            score=c.score,
            inscribed_radius_px=c.inscribed_radius_px,
            nearest_neighbour_px=c.nearest_neighbour_px,
            pickable=c.pickable,
            reject_reason=c.reject_reason,
            features=None if c.features is None else ColonyFeatures(**asdict(c.features)),
        )
        for c in seg.result.colonies
    ]
    dish = None
    if seg.dish is not None:
        dish = Dish(center=PixelPoint(u=seg.dish.u, v=seg.dish.v), radius_px=seg.dish.radius_px)
    total = decode_ms + seg.model_ms + seg.post_ms
    return SegmentReply(
        width=width,
        height=height,
        dish=dish,
        colonies=cols,
        n_pickable=sum(c.pickable for c in cols),
        model=model_name,
        timing=SegmentTiming(decode_ms=decode_ms, model_ms=seg.model_ms, post_ms=seg.post_ms,
                             total_ms=total),
    )


class VisionHandlers:
    """The segment handler: pure request + bytes -> reply (or a `ServiceError`)."""

    def __init__(self, cfg: VisionConfig) -> None:
        from colonypick.services.vision.inference import Segmenter

        self.cfg = cfg
        self.segmenter = Segmenter(Path(cfg.weights) if cfg.weights else None,
                                   backend=cfg.backend, threads=cfg.threads, device=cfg.device,
                                   headroom=cfg.headroom)
        self._lock = threading.Lock()  # one network call at a time
        self.n_served = 0
        self._warm_up()

    def _warm_up(self) -> None:
        """Run one blank frame through everything so the first query pays no import cost."""
        import numpy as np

        from colonypick.services.vision.postprocess import PostConfig

        frame = np.full((240, 320, 3), 128, np.uint8)
        self.segmenter.segment(frame, PostConfig(), "auto")

    def info(self) -> dict[str, Any]:
        """The `extra` of `vision/info`: model, input size, metrics, device, backend."""
        meta = self.segmenter.meta
        best = meta.get("metrics", {}).get("best", {})
        return {
            "model": self.segmenter.name,
            "weights": str(self.segmenter.weights),
            "input_size": list(self.segmenter.input_size),
            "headroom": self.segmenter.headroom,
            "parameters": meta.get("parameters"),
            "training_metrics": {k: best.get(k) for k in ("val_iou", "val_dice", "epoch")},
            "evaluation": meta.get("evaluation"),
            "device": self.segmenter.device,
            "backend": self.segmenter.backend,
            "n_served": self.n_served,
        }

    def segment(self, req: SegmentRequest, blob: bytes) -> SegmentReply | tuple[SegmentReply,
                                                                                 bytes]:
        """Answer one `vision/segment` query."""
        import cv2

        from colonypick.services.vision.inference import NoDishError, decode_image
        from colonypick.services.vision.postprocess import PostConfig

        t0 = time.perf_counter()
        try:
            img = decode_image(blob, self.cfg.max_pixels, self.cfg.max_image_bytes)
        except ValueError as exc:  # an ImageError: measured from its header, refused undecoded
            details = {"reason": "bad_image", **getattr(exc, "details", {})}
            raise ServiceError("invalid_request", str(exc), details) from None
        decode_ms = 1000 * (time.perf_counter() - t0)
        h, w = img.shape[:2]
        lo, hi = self.cfg.min_side_px, self.cfg.max_side_px
        if min(w, h) < lo or max(w, h) > hi:
            raise ServiceError(
                "invalid_request",
                f"image is {w}x{h} px; each side must be within {lo}..{hi} px",
                {"reason": "bad_size", "width": w, "height": h},
            )
        post = PostConfig(threshold=req.threshold, strategy=req.strategy,
                          min_area_px=req.min_area_px, max_area_px=req.max_area_px,
                          min_circularity=req.min_circularity, isolation_px=req.isolation_px,
                          min_pick_score=req.min_pick_score)
        with self._lock:
            try:
                seg = self.segmenter.segment(img, post, req.dish_mode)
            except NoDishError as exc:
                raise ServiceError("invalid_request", str(exc), {"reason": "no_dish"}) from None
            self.n_served += 1
        reply = to_reply(seg, w, h, self.segmenter.name, decode_ms)
        if not req.return_mask:
            return reply
        ok, png = cv2.imencode(".png", seg.result.labels.astype("uint16"))
        if not ok:
            raise ServiceError("internal", "could not encode the mask PNG")
        reply.mask_encoding = "image/png"
        return reply, png.tobytes()


def load(args: argparse.Namespace) -> VisionConfig:
    """The vision config from `--config`, the environment and the bus flags."""
    return load_config(VisionConfig, getattr(args, "config", None), "vision", bus_overrides(args))


def serve_every_station(svc: Service) -> str:
    """Make `svc`'s vision worker one that every station finds: `serve_all_stations`.

    An orchestrator calls `colonypick/<its station>/vision/segment` only once it sees the token
    `colonypick/<its station>/alive/vision` (it waits, PAUSED "waiting for vision", meanwhile), and
    `colonypick status` asks the `info` of each token it lists. So a worker for every station
    serves `colonypick/*/vision/info` beside its own station's and holds the token
    `colonypick/*/alive/vision` beside its own: both match every station's key expressions, so
    each orchestrator sees vision alive, and sees it go when the worker goes. A query's reply goes
    back to the session that asked, on the key it asked (`bus._serve` answers on the query's key
    expression), so station `b`'s segment reply reaches station `b`'s orchestrator only.

    Returns the segment key to serve, `colonypick/*/vision/segment`.
    """
    every = Keys("*")
    svc.serve(every.info("vision"), Empty, lambda _req: svc.info())
    token = svc.session.liveliness().declare_token(every.alive("vision"))
    svc.on_close(token.undeclare)
    return every.vision_segment


def setup(svc: Service, cfg: VisionConfig) -> VisionHandlers:
    """Load the model and declare `vision/segment` (every station's: `serve_every_station`)."""
    handlers = VisionHandlers(cfg)
    key = serve_every_station(svc) if cfg.serve_all_stations else None
    svc.answer("segment", handlers.segment, key=key)
    svc.info_extra = handlers.info
    return handlers


def main(args: argparse.Namespace) -> int:
    """Entry of `colonypick serve vision`."""
    return run_service("vision", load(args), setup)
