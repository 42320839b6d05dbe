"""Fixtures of the vision tests: drawn plates, a tiny checkpoint trained here, one torch thread."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.vision.drawn import write_set


@pytest.fixture(autouse=True, scope="session")
def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def drawn_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 drawn 160x120 plates (images/, masks/, instances/)."""
    return write_set(tmp_path_factory.mktemp("drawn"), 10, seed=3, size=(160, 120), n_colonies=5,
                     r_range=(4, 8))


@pytest.fixture(scope="session")
def tiny_ckpt(drawn_set: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny U-Net trained for 2 epochs on the drawn plates by the training code."""
    from colonypick.services.vision.data import mask_folder_pairs
    from colonypick.services.vision.train import TrainConfig, train

    out = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    pairs = mask_folder_pairs(drawn_set / "images", drawn_set / "masks")
    train(TrainConfig(train_pairs=pairs, out=out, epochs=2, batch_size=4, augment_factor=2,
                      input_size=(160, 120), crop=None, base=4, depth=2, lr=5e-3))
    return out
