"""The int8 copy of the weights: made by `vision quantize`, used only while it matches them."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from colonypick.services.vision.inference import DEFAULT_WEIGHTS, Segmenter
from colonypick.services.vision.quantize import quantize
from colonypick.services.vision.runtime import file_sha256, int8_path, int8_source
from colonypick.services.vision.train import mask_scores
from colonypick.sim.synthetic import render_sample
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def quantized(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the shipped weights with an int8 copy calibrated on two renders."""
    w = tmp_path_factory.mktemp("int8") / "w.pt"
    shutil.copy(DEFAULT_WEIGHTS, w)
    quantize(w, n_synth=2, seed=3)
    return w


def test_the_shipped_int8_copy_is_made_from_the_shipped_weights() -> None:
    # new weights without `vision quantize` would silently serve float32: fail here instead
    assert int8_source(int8_path(DEFAULT_WEIGHTS)) == file_sha256(DEFAULT_WEIGHTS)
    assert Segmenter(threads=1).backend == "int8"


def test_int8_finds_the_same_colonies_as_float32(quantized: Path) -> None:
    q = Segmenter(quantized, backend="auto", threads=1)
    f = Segmenter(quantized, backend="onnx", threads=1)
    assert q.backend == "int8" and f.backend == "onnx"
    for seed in (101, 102, 103):  # renders the calibration never saw
        img = render_sample(seed, (640, 480))[0]
        pq, pf = q.probability(img), f.probability(img)
        assert pq.shape == pf.shape == (480, 640)
        if (pf > 0.5).any():
            assert mask_scores(pq > 0.5, pf > 0.5)[0] >= 0.85
        assert float(np.abs(pq - pf).mean()) < 0.02
    tile = render_sample(104, (640, 480))[0][100:200, 200:300]  # another size: dynamic axes
    assert q.probability(tile).shape == (100, 100)


def test_a_stale_int8_copy_is_not_used(quantized: Path, tmp_path: Path,
                                       caplog: pytest.LogCaptureFixture) -> None:
    w = tmp_path / "w.pt"
    shutil.copy(quantized, w)
    shutil.copy(int8_path(quantized), int8_path(w))
    assert Segmenter(w, threads=1).backend == "int8"
    w.write_bytes(w.read_bytes() + b"\0")  # the weights changed after quantizing
    with caplog.at_level(logging.WARNING):
        assert Segmenter(w, threads=1).backend == "onnx"
    assert "quantize" in caplog.text
    with pytest.raises(FileNotFoundError, match="quantize"):
        Segmenter(w, backend="int8", threads=1)
    int8_path(w).write_bytes(b"not onnx")
    assert Segmenter(w, threads=1).backend == "onnx"


def test_cli_quantize_writes_the_copy_beside_the_weights(tmp_path: Path) -> None:
    w = tmp_path / "m.pt"
    shutil.copy(DEFAULT_WEIGHTS, w)
    r = run_cli("vision", "quantize", "--weights", str(w), "--n", "1", "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["out"] == str(int8_path(w)) and out["source_sha256"] == file_sha256(w)
    assert int8_source(int8_path(w)) == file_sha256(w)

