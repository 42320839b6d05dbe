"""The network at run time: a checkpoint loaded for one of the backends, chosen by name.

Backends: "torch" (PyTorch, CPU or CUDA), "onnx" (ONNX Runtime on the CPU, the model exported
to float32 ONNX in memory) and "int8" (ONNX Runtime on the int8 copy that
`colonypick vision quantize` writes beside the checkpoint, about twice as fast as float32 on a
CPU). An int8 copy records the SHA-256 of the checkpoint it was made from and is used only while
that checkpoint is unchanged, so stale weights are never served. The naming, the digest and the
ONNX export live here, where they are read; :mod:`.quantize` only calibrates and writes.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from colonypick.services.vision.defaults import DEFAULT_INPUT_SIZE
from colonypick.services.vision.model import UNet, load_checkpoint

logger = logging.getLogger(__name__)

#: The shipped checkpoint (fp16), with its model card and evaluation figures beside it.
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.pt"

#: ONNX metadata keys of an int8 copy: the digest of its checkpoint, and what calibrated it.
SOURCE_KEY = "colonypick.source_sha256"
CALIBRATION_KEY = "colonypick.calibration"


def int8_path(weights: Path) -> Path:
    """Where the int8 copy of checkpoint `weights` lives: `<stem>.int8.onnx` beside it."""
    return weights.with_suffix(".int8.onnx")


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def int8_source(path: Path) -> str | None:
    """The checkpoint digest recorded in an int8 file, None when it has none or is unreadable."""
    import onnx

    try:
        m = onnx.load(str(path), load_external_data=False)
    except Exception:  # a truncated or foreign file: not ours to use
        return None
    props = {p.key: p.value for p in m.metadata_props}
    return props.get(SOURCE_KEY)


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


def checkpoint_input_size(meta: dict[str, Any]) -> tuple[int, int]:
    """The input size (w, h) a checkpoint's meta records, :data:`DEFAULT_INPUT_SIZE` if none."""
    w, h = meta.get("input_size", DEFAULT_INPUT_SIZE)
    return int(w), int(h)


def has_onnx() -> bool:
    """Whether the ONNX exporter and ONNX Runtime are both importable."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def int8_copy(weights: Path) -> Path | None:
    """The int8 copy of `weights` when there is one made from these very weights."""
    path = int8_path(weights)
    if not path.is_file():
        return None
    if int8_source(path) != file_sha256(weights):
        logger.warning("%s was not made from %s as it is now (re-run `colonypick vision "
                       "quantize`): using float32", path, weights)
        return None
    return path


def onnx_session(model: UNet | None, input_size: tuple[int, int], threads: int,
                 path: Path | None = None) -> Any:
    """An ONNX Runtime CPU session of the file `path`, else of `model` (float32, in memory).

    `path` is the int8 copy; the in-memory export has dynamic H and W.
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    if path is not None:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    assert model is not None
    return ort.InferenceSession(export_onnx(model, input_size), so,
                                providers=["CPUExecutionProvider"])


class Runtime:
    """A checkpoint loaded for one backend: (1, 3, H, W) float32 input in, logits out."""

    def __init__(self, weights: Path | None = None, backend: str = "auto", threads: int = 2,
                 device: str = "cpu") -> None:
        """Load `weights` (default: the shipped ones) for `backend` (see defaults.BACKENDS).

        "auto" on the CPU takes the first of int8 (when a copy made from these weights is
        there), onnx (when `onnx` and `onnxruntime` are importable), torch; CUDA
        (device="cuda") always uses torch, as the ONNX sessions here run on the CPU provider.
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
        self.input_size = checkpoint_input_size(self.meta)
        self.name = str(self.meta.get("model_name", self.weights.stem))
        self.threads = threads
        #: the ONNX Runtime session of the "int8" and "onnx" backends; None for "torch"
        self.session: Any = None
        int8 = int8_copy(self.weights) if device == "cpu" and backend in ("auto", "int8") \
            else None
        if backend == "auto":
            backend = "torch" if device != "cpu" else (
                ("int8" if int8 else "onnx") if has_onnx() else "torch")
        if backend == "int8":
            if int8 is None:
                raise FileNotFoundError(f"no int8 copy of {self.weights} made from it (run "
                                        "`colonypick vision quantize`)")
            self.session = onnx_session(None, self.input_size, threads, int8)
        elif backend == "onnx":
            self.session = onnx_session(self.model, self.input_size, threads)
        elif backend != "torch":
            raise ValueError(f"unknown backend {backend!r}")
        else:
            torch.set_num_threads(threads)
        self.backend = backend

    def logits(self, x: np.ndarray) -> np.ndarray:
        """Logits (H, W) float32 of one padded network input `x` (1, 3, H, W) float32."""
        if self.session is not None:
            out: np.ndarray = self.session.run(None, {"image": x})[0][0, 0]
            return out
        import torch

        with torch.inference_mode():
            return self.model(torch.from_numpy(x).to(self.device))[0, 0].float().cpu().numpy()
