"""Run a trained U-Net on images of any size: scaling, backends (ONNX Runtime or torch), timing.

How images are scaled: an image smaller than the model input size recorded in the checkpoint
(640x480 for the default weights) is enlarged to fit inside it, aspect ratio kept (a 100x100 tile
becomes 480x480, the scale the real tiles were trained at); a larger one is shrunk only as far
as it must to fit inside `headroom` times that size (2 by default, see :data:`INPUT_HEADROOM`),
and never enlarged by it: the smallest colonies keep their pixels, and through the default
weights a 1280x960 frame runs whole, a 1920x1080 one at 1280x720.
Area interpolation down, bilinear up; padded by edge
replication to a multiple of the model's `pad_multiple`; the probability map is cropped and
resized back to the original size, so every output (mask, centroid, pick point, area) is in the
original image's pixels.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colonypick.services.vision.config import INPUT_HEADROOM
from colonypick.services.vision.model import PAD_MULTIPLE, UNet, load_checkpoint
from colonypick.services.vision.postprocess import (
    DishRegion,
    PostConfig,
    PostResult,
    find_dish,
    postprocess,
)

logger = logging.getLogger(__name__)

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.pt"
DEFAULT_INPUT_SIZE = (320, 240)


class NoDishError(ValueError):
    """The image shows no Petri dish (and the request needs one)."""


def check_headroom(headroom: float) -> float:
    """`headroom` as a float when it is >= 1 (NaN is not); ValueError otherwise."""
    if not headroom >= 1.0:  # nan too
        raise ValueError(f"headroom must be >= 1, got {headroom}")
    return float(headroom)


def fit_size(w: int, h: int, max_wh: tuple[int, int], headroom: float = 1.0
             ) -> tuple[int, int, float]:
    """Size (w', h') of an image (w, h) for a model of input size `max_wh`, and the scale.

    An image that fits inside `max_wh` is enlarged to fit it; a larger one is shrunk to fit
    inside `headroom` x `max_wh`, but never enlarged by the headroom (scale at most 1).
    """
    s = min(max_wh[0] / w, max_wh[1] / h)
    if s < 1.0:
        s = min(1.0, s * check_headroom(headroom))
    return max(1, round(w * s)), max(1, round(h * s)), s


def to_model_input(image_rgb: np.ndarray, max_wh: tuple[int, int], multiple: int = PAD_MULTIPLE,
                   headroom: float = 1.0) -> tuple[np.ndarray, int, int]:
    """(H, W, 3) uint8 RGB -> (1, 3, H', W') float32 in [0, 1], plus the unpadded (w', h').

    The image is scaled by :func:`fit_size` (`max_wh`, `headroom`); H' and W' are padded up to
    multiples of `multiple` (the model's ``cfg.pad_multiple``).
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"need an RGB image (H, W, 3), got shape {image_rgb.shape}")
    h, w = image_rgb.shape[:2]
    nw, nh, s = fit_size(w, h, max_wh, headroom)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    small = cv2.resize(image_rgb, (nw, nh), interpolation=interp)
    ph = (-nh) % multiple
    pw = (-nw) % multiple
    if ph or pw:
        small = cv2.copyMakeBorder(small, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    # HWC uint8 -> NCHW float32 / 255, a channel at a time into one array (4x faster than
    # astype + transpose + divide, bit for bit the same values)
    x = np.empty((1, 3, *small.shape[:2]), np.float32)
    for c, plane in enumerate(cv2.split(small)):
        np.divide(plane, np.float32(255.0), out=x[0, c], dtype=np.float32)
    return x, nw, nh


@dataclass
class Segmentation:
    """One image segmented: instances, the dish and where the time went [ms]."""

    result: PostResult
    dish: DishRegion | None
    prob: np.ndarray
    model_ms: float
    post_ms: float


class Segmenter:
    """A loaded model plus its pre/post-processing. Thread-unsafe: one call at a time."""

    def __init__(self, weights: Path | None = None, backend: str = "auto", threads: int = 2,
                 device: str = "cpu", headroom: float = INPUT_HEADROOM) -> None:
        """Load `weights` (default: the shipped ones) for `backend` "auto"|"int8"|"onnx"|"torch".

        headroom: how far a frame larger than the model's input size is spared shrinking (see
        :func:`fit_size`, :data:`INPUT_HEADROOM`); 1.0 shrinks it to the input size.

        "int8": ONNX Runtime on the int8 copy beside the weights (see
        :mod:`colonypick.services.vision.quantize`),
        "onnx": ONNX Runtime in float32, "torch": PyTorch.
        "auto" on the CPU takes the first of int8 (when a copy made from these weights is there),
        onnx (when `onnx` and `onnxruntime` are importable), torch; CUDA (device="cuda") always
        uses torch.
        """
        import torch

        self.weights = Path(weights) if weights else DEFAULT_WEIGHTS
        if not self.weights.is_file():
            raise FileNotFoundError(f"no weights at {self.weights}")
        self.device = device
        self.model, self.meta = load_checkpoint(self.weights, device=device)
        sidecar = self.weights.with_suffix(".json")
        if sidecar.is_file():  # evaluation figures recorded after training, if any
            try:
                extra = json.loads(sidecar.read_text())
                if isinstance(extra, dict) and "evaluation" in extra:
                    self.meta["evaluation"] = extra["evaluation"]
            except ValueError:
                logger.warning("ignoring unreadable %s", sidecar)
        self.input_size: tuple[int, int] = tuple(self.meta.get("input_size", DEFAULT_INPUT_SIZE))
        self.name = str(self.meta.get("model_name", self.weights.stem))
        self.threads = threads
        self.headroom = check_headroom(headroom)  # a bad one fails at load, not at a frame
        self._ort: Any = None
        int8 = _int8_copy(self.weights) if device == "cpu" and backend in ("auto", "int8") \
            else None
        if backend == "auto":
            backend = "torch" if device != "cpu" else (
                ("int8" if int8 else "onnx") if _has_onnx() else "torch")
        if backend == "int8":
            if int8 is None:
                raise FileNotFoundError(f"no int8 copy of {self.weights} made from it (run "
                                        "`colonypick vision quantize`)")
            self._ort = _onnx_session(None, self.input_size, threads, int8)
        elif backend == "onnx":
            self._ort = _onnx_session(self.model, self.input_size, threads)
        elif backend != "torch":
            raise ValueError(f"unknown backend {backend!r}")
        else:
            torch.set_num_threads(threads)
        self.backend = backend
        logger.info("vision model %s loaded from %s (backend %s, input %s)", self.name,
                    self.weights, backend, self.input_size)

    def probability(self, image_rgb: np.ndarray) -> np.ndarray:
        """Colony probability (H, W) float32 in [0, 1] for an RGB uint8 image (H, W, 3)."""
        h, w = image_rgb.shape[:2]
        x, nw, nh = to_model_input(image_rgb, self.input_size, self.model.cfg.pad_multiple,
                                   self.headroom)
        if self._ort is not None:
            logits = self._ort.run(None, {"image": x})[0][0, 0]
        else:
            import torch

            with torch.inference_mode():
                logits = self.model(torch.from_numpy(x).to(self.device))[0, 0].float().cpu().numpy()
        logits = np.ascontiguousarray(logits[:nh, :nw], np.float32)
        # sigmoid at the model's resolution (fewer pixels when the image was shrunk), then
        # resize the probability
        prob: np.ndarray = np.clip(logits, -30, 30)
        np.negative(prob, out=prob)
        np.exp(prob, out=prob)
        prob += 1.0
        np.reciprocal(prob, out=prob)
        if (nw, nh) != (w, h):
            prob = cv2.resize(prob, (w, h), interpolation=cv2.INTER_LINEAR)
        return prob

    def segment(self, image_rgb: np.ndarray, cfg: PostConfig, dish_mode: str = "required"
                ) -> Segmentation:
        """Segment one RGB uint8 image (H, W, 3).

        dish_mode: "required" (raise :class:`NoDishError` when no dish is found), "auto" (use the
        dish when found, else the whole image) or "off" (whole image; for close-up tiles).
        """
        t0 = time.perf_counter()
        prob = self.probability(image_rgb)
        dish = None
        if dish_mode != "off":
            dish = find_dish(image_rgb, prob)
            if dish is None and dish_mode == "required":
                raise NoDishError("no Petri dish found in the image")
        t1 = time.perf_counter()
        result = postprocess(prob, image_rgb, cfg, dish)
        t2 = time.perf_counter()
        return Segmentation(result=result, dish=dish, prob=prob,
                            model_ms=1000 * (t1 - t0), post_ms=1000 * (t2 - t1))


def _has_onnx() -> bool:
    """Whether the ONNX exporter and ONNX Runtime are both importable."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def _onnx_session(model: UNet | None, input_size: tuple[int, int], threads: int,
                  path: Path | None = None) -> Any:
    """An ONNX Runtime CPU session of the file `path`, else of `model` (float32, in memory).

    `path` is the int8 copy; the in-memory export has dynamic H and W.
    """
    import onnxruntime as ort

    from colonypick.services.vision.quantize import export_onnx

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    if path is not None:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    assert model is not None
    return ort.InferenceSession(export_onnx(model, input_size), so,
                                providers=["CPUExecutionProvider"])


def _int8_copy(weights: Path) -> Path | None:
    """The int8 copy of `weights` when there is one made from these very weights."""
    from colonypick.services.vision.quantize import file_sha256, int8_path, int8_source

    path = int8_path(weights)
    if not path.is_file():
        return None
    if int8_source(path) != file_sha256(weights):
        logger.warning("%s was not made from %s as it is now (re-run `colonypick vision "
                       "quantize`): using float32", path, weights)
        return None
    return path


def decode_image(blob: bytes) -> np.ndarray:
    """Decode encoded image bytes (PNG, JPEG, ...) to RGB uint8 (H, W, 3).

    Raises ValueError with a reason a person can act on: empty, undecodable, not 8-bit, not
    colour (1 or 2 channels). A 4-channel image loses its alpha.
    """
    if not blob:
        raise ValueError("empty image payload")
    arr = np.frombuffer(blob, np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ValueError("image payload could not be decoded (expected PNG or JPEG bytes)")
    if img.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2 or img.shape[2] not in (3, 4):
        ch = 1 if img.ndim == 2 else img.shape[2]
        raise ValueError(f"expected a colour image with 3 channels, got {ch}")
    code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.ascontiguousarray(cv2.cvtColor(img, code))


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file to RGB uint8 (H, W, 3) via :func:`decode_image`."""
    return decode_image(Path(path).read_bytes())
