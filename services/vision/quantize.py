"""An int8 copy of a checkpoint for ONNX Runtime on the CPU: about twice as fast as float32.

`colonypick vision quantize --weights W` exports the U-Net of checkpoint W to ONNX (dynamic
height and width), calibrates the activation ranges on seeded synthetic renders (and any image
folders given) scaled as the service scales frames, and writes static QDQ int8 quantization
(weights per channel, int8; activations uint8) beside it as `<W stem>.int8.onnx`. The file
records the SHA-256 of the checkpoint it came from:
:class:`~colonypick.services.vision.inference.Segmenter`
uses it only while that checkpoint is unchanged, and falls back to float32 otherwise.
"""

from __future__ import annotations

import hashlib
import io
import logging
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SOURCE_KEY = "colonypick.source_sha256"
CALIBRATION_KEY = "colonypick.calibration"


def int8_path(weights: Path) -> Path:
    """Where the int8 copy of checkpoint `weights` lives: `<stem>.int8.onnx` beside it."""
    return weights.with_suffix(".int8.onnx")


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def export_onnx(model: Any, input_size: tuple[int, int]) -> bytes:
    """The U-Net as ONNX bytes (opset 17), input "image" (1, 3, H, W), H and W dynamic."""
    import torch

    multiple = model.cfg.pad_multiple

    def up(v: int) -> int:
        return v + (-v) % multiple

    buf = io.BytesIO()
    x = torch.zeros(1, 3, up(input_size[1]), up(input_size[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.cpu().eval(), (x,), buf,  # type: ignore[arg-type]
                          dynamo=False, input_names=["image"],
                          output_names=["logits"], opset_version=17,
                          dynamic_axes={"image": {2: "h", 3: "w"}, "logits": {2: "h", 3: "w"}})
    return buf.getvalue()


def int8_source(path: Path) -> str | None:
    """The checkpoint digest recorded in an int8 file, None when it has none or is unreadable."""
    import onnx

    try:
        m = onnx.load(str(path), load_external_data=False)
    except Exception:  # a truncated or foreign file: not ours to use
        return None
    props = {p.key: p.value for p in m.metadata_props}
    return props.get(SOURCE_KEY)


def calibration_images(n: int, seed: int) -> list[np.ndarray]:
    """`n` seeded synthetic plate renders (RGB uint8, 640x480) for the activation ranges."""
    from colonypick.services.vision.synth import image_seed
    from colonypick.sim.synthetic import render_sample

    return [render_sample(image_seed(seed, i), (640, 480))[0] for i in range(n)]


def quantize(weights: Path, out: Path | None = None, images: Sequence[np.ndarray] = (),
             n_synth: int = 16, seed: int = 7) -> dict[str, Any]:
    """Write the int8 copy of checkpoint `weights` (default path :func:`int8_path`).

    images: extra calibration images (RGB uint8, any size) besides `n_synth` renders of `seed`.
    Returns a summary (path, sizes, calibration).
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from colonypick.services.vision.inference import (
        DEFAULT_INPUT_SIZE,
        INPUT_HEADROOM,
        to_model_input,
    )
    from colonypick.services.vision.model import load_checkpoint

    weights = Path(weights)
    out = Path(out) if out is not None else int8_path(weights)
    sha = file_sha256(weights)  # of the bytes about to be quantized
    model, meta = load_checkpoint(weights)
    input_size: tuple[int, int] = tuple(meta.get("input_size", DEFAULT_INPUT_SIZE))
    frames = calibration_images(n_synth, seed) + list(images)
    if not frames:
        raise ValueError("no calibration images")
    # calibrated at the scale the service runs them (a 640x480 render at its own size)
    tensors = [to_model_input(img, input_size, model.cfg.pad_multiple, INPUT_HEADROOM)[0]
               for img in frames]

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it: Iterator[np.ndarray] = iter(tensors)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            return None if x is None else {"image": x}

    with tempfile.TemporaryDirectory(prefix="colonypick-int8-") as tmp:
        f32, pre, q = Path(tmp, "f32.onnx"), Path(tmp, "pre.onnx"), Path(tmp, "int8.onnx")
        f32.write_bytes(export_onnx(model, input_size))
        quant_pre_process(str(f32), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(q), _Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8)
        m = onnx.load(str(q))
    calib = f"{n_synth} synthetic renders (seed {seed}) + {len(images)} images"
    onnx.helper.set_model_props(m, {SOURCE_KEY: sha, CALIBRATION_KEY: calib})
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(out))
    logger.info("int8 copy of %s written to %s (%s)", weights, out, calib)
    return {"out": str(out), "bytes": out.stat().st_size, "source": str(weights),
            "source_sha256": sha, "calibration": calib}
