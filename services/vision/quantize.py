"""Write the int8 copy of a checkpoint for ONNX Runtime on the CPU (about 2x float32's speed).

`colonypick vision quantize --weights W` exports the U-Net of checkpoint W to ONNX (dynamic
height and width), calibrates the activation ranges on seeded synthetic renders (and any image
folders given) scaled as the service scales frames, and writes static QDQ int8 quantization
(weights per channel, int8; activations uint8) beside it as `<W stem>.int8.onnx`, stamped with
the SHA-256 of the checkpoint. Where the copy lives, the stamp and the export are those of
:mod:`colonypick.services.vision.runtime`, which reads them.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from colonypick.services.vision.defaults import INPUT_HEADROOM, RENDER_SIZE
from colonypick.services.vision.model import load_checkpoint
from colonypick.services.vision.preprocess import to_model_input
from colonypick.services.vision.runtime import (
    CALIBRATION_KEY,
    SOURCE_KEY,
    checkpoint_input_size,
    export_onnx,
    file_sha256,
    int8_path,
)

logger = logging.getLogger(__name__)


def calibration_images(n: int, seed: int) -> list[np.ndarray]:
    """`n` seeded synthetic plate renders (RGB uint8, :data:`RENDER_SIZE`) for the ranges."""
    from colonypick.services.vision.synth import image_seed
    from colonypick.sim.synthetic import render_sample

    return [render_sample(image_seed(seed, i), RENDER_SIZE)[0] for i in range(n)]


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

    weights = Path(weights)
    out = Path(out) if out is not None else int8_path(weights)
    sha = file_sha256(weights)  # of the bytes about to be quantized
    model, meta = load_checkpoint(weights)
    input_size = checkpoint_input_size(meta)
    frames = calibration_images(n_synth, seed) + list(images)
    if not frames:
        raise ValueError("no calibration images")
    # calibrated at the scale the service runs them (a render of RENDER_SIZE at its own size)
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
