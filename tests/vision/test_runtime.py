"""The runtime: a checkpoint's input size, and the backends by name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from colonypick.services.vision.defaults import BACKENDS, DEFAULT_INPUT_SIZE
from colonypick.services.vision.model import create_model, save_checkpoint
from colonypick.services.vision.preprocess import to_model_input
from colonypick.services.vision.runtime import Runtime


def test_a_checkpoint_runs_at_the_size_it_records_else_the_default(tmp_path: Path) -> None:
    net = create_model("unet", base=4, depth=2).eval()
    save_checkpoint(tmp_path / "rec.pt", net, {"input_size": [200, 150]})
    save_checkpoint(tmp_path / "none.pt", net, {})
    assert Runtime(tmp_path / "rec.pt", "torch", threads=1).input_size == (200, 150)
    assert Runtime(tmp_path / "none.pt", "torch", threads=1).input_size == DEFAULT_INPUT_SIZE
    assert Runtime(backend="torch", threads=1).input_size == DEFAULT_INPUT_SIZE  # the shipped


def test_the_backends_by_name_give_the_same_logits_and_a_wrong_name_is_refused(
        tmp_path: Path) -> None:
    net = create_model("unet", base=4, depth=2).eval()
    save_checkpoint(tmp_path / "m.pt", net, {"input_size": [96, 64]})
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3)).astype(np.uint8)
    x, _, _ = to_model_input(img, (96, 64), net.cfg.pad_multiple)
    torch_rt = Runtime(tmp_path / "m.pt", "torch", threads=1)
    onnx_rt = Runtime(tmp_path / "m.pt", "onnx", threads=1)
    assert (torch_rt.backend, onnx_rt.backend) == ("torch", "onnx")
    assert torch_rt.session is None and onnx_rt.session is not None
    np.testing.assert_allclose(onnx_rt.logits(x), torch_rt.logits(x), atol=1e-3)
    with pytest.raises(ValueError, match="unknown backend"):
        Runtime(tmp_path / "m.pt", "tensorrt", threads=1)
    with pytest.raises(FileNotFoundError, match="int8"):
        Runtime(tmp_path / "m.pt", "int8", threads=1)  # no copy made from these weights
    assert set(BACKENDS) == {"auto", "int8", "onnx", "torch"}
