"""A compact U-Net for colony segmentation, created by name, saved as config plus weights.

Example:
    >>> import torch
    >>> from colonypick.services.vision.model import create_model
    >>> net = create_model("unet", base=8, depth=3)
    >>> net(torch.zeros(1, 3, 240, 320)).shape
    torch.Size([1, 1, 240, 320])
    >>> fast = create_model("unet", base=16, depth=4, s2d=2, max_channels=64)
    >>> fast(torch.zeros(1, 3, 256, 320)).shape, fast.cfg.pad_multiple
    (torch.Size([1, 1, 256, 320]), 32)
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

logger = logging.getLogger(__name__)

#: Inputs of the original architecture (s2d=1, depth <= 4) are padded to a multiple of this;
#: a model's own multiple is :attr:`UNetConfig.pad_multiple`.
PAD_MULTIPLE = 16


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of a :class:`UNet` (everything needed to rebuild it)."""

    in_channels: int = 3
    base: int = 8
    depth: int = 3
    # space-to-depth factor: the image enters as s2d x s2d pixel blocks stacked as channels
    # (PixelUnshuffle) and the logits leave through PixelShuffle, so the U-Net runs at 1/s2d of
    # the resolution with no pixel thrown away: 1 is the classic U-Net
    s2d: int = 1
    max_channels: int = 0  # cap on the channels of the deeper levels (0: base * 2**level)

    @property
    def pad_multiple(self) -> int:
        """Input height and width must be multiples of this."""
        return self.s2d * 2**self.depth

    def channels(self) -> list[int]:
        """Channels at each level, full scale first."""
        c = [self.base * 2**i for i in range(self.depth + 1)]
        return [min(v, self.max_channels) for v in c] if self.max_channels else c


def _block(c_in: int, c_out: int) -> nn.Sequential:
    """Two 3x3 conv + BatchNorm + ReLU layers: (B, c_in, H, W) -> (B, c_out, H, W)."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """U-Net (Ronneberger et al. 2015) with `depth` poolings and `base` channels at full scale.

    Input (B, 3, H, W) float in [0, 1] (RGB), H and W multiples of ``cfg.pad_multiple``; output
    (B, 1, H, W) logits of "colony". With ``s2d=2`` the network sees 2x2 pixel blocks as 12
    channels and predicts the 4 logits of each block: half the resolution inside, twice the
    channels for the same cost, which on a CPU is both faster and more accurate than the
    full-resolution net of the same budget.
    """

    def __init__(self, cfg: UNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or UNetConfig()
        c = self.cfg.channels()
        k = self.cfg.s2d
        self.stem = _block(self.cfg.in_channels * k * k, c[0])
        self.down = nn.ModuleList(_block(c[i], c[i + 1]) for i in range(self.cfg.depth))
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList(
            nn.ConvTranspose2d(c[i + 1], c[i], 2, stride=2) for i in reversed(range(self.cfg.depth))
        )
        self.dec = nn.ModuleList(_block(2 * c[i], c[i]) for i in reversed(range(self.cfg.depth)))
        self.head = nn.Conv2d(c[0], k * k, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (B, 1, H, W) for images (B, 3, H, W) in [0, 1]."""
        x = x - 0.5  # centre the input: no separate normalisation step to forget at inference
        if self.cfg.s2d > 1:
            x = nn.functional.pixel_unshuffle(x, self.cfg.s2d)
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(self.pool(skips[-1])))
        y = skips.pop()
        for up, dec in zip(self.up, self.dec, strict=True):
            y = up(y)
            y = dec(torch.cat([y, skips.pop()], dim=1))
        out: torch.Tensor = self.head(y)
        if self.cfg.s2d > 1:
            out = nn.functional.pixel_shuffle(out, self.cfg.s2d)
        return out


_FACTORY: dict[str, type[UNet]] = {"unet": UNet}


def create_model(name: str = "unet", **kwargs: Any) -> UNet:
    """Build a model by name ("unet") with :class:`UNetConfig` fields as keyword arguments."""
    if name not in _FACTORY:
        raise ValueError(f"unknown model {name!r}; known: {sorted(_FACTORY)}")
    return _FACTORY[name](UNetConfig(**kwargs))


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def save_checkpoint(path: Path, model: UNet, meta: dict[str, Any]) -> None:
    """Save `model` as {name, config, state_dict (fp16), meta} to `path` (a .pt file).

    Weights are stored in half precision to keep the shipped file small; they are loaded back
    as float32.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = json.loads(json.dumps(meta, default=str))  # plain types: loadable with weights_only
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    torch.save(
        {"name": "unet", "config": asdict(model.cfg), "state_dict": state, "meta": meta}, path
    )


def load_checkpoint(path: Path, device: str = "cpu") -> tuple[UNet, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`; returns (model in eval mode, meta)."""
    ckpt = torch.load(path, map_location=device, weights_only=True)
    model = create_model(ckpt.get("name", "unet"), **ckpt["config"])
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in ckpt["state_dict"].items()}
    model.load_state_dict(state)
    model.to(device).eval()
    return model, dict(ckpt.get("meta", {}))


def average_checkpoints(paths: list[Path], fractions: list[float] | None = None
                        ) -> tuple[UNet, dict[str, Any]]:
    """The weighted mean of checkpoints of one architecture (a "model soup"); (model, meta).

    Runs fine-tuned from one start stay in one basin, so their mean is a model too, often
    better than each on what the other was tuned for. `fractions` (default equal) must be
    positive and sum to 1. Integer buffers (BatchNorm's batch count) come from the first.
    The meta is the first checkpoint's, with `metrics` replaced by the parents (path,
    fraction, command, best validation figures) under `averaged_from`.
    """
    if len(paths) < 2:
        raise ValueError("need at least two checkpoints to average")
    fr = [1.0 / len(paths)] * len(paths) if fractions is None else [float(f) for f in fractions]
    if len(fr) != len(paths) or min(fr) <= 0 or abs(sum(fr) - 1.0) > 1e-6:
        raise ValueError(f"fractions {fr} must be one positive value per checkpoint, summing to 1")
    loaded = [load_checkpoint(Path(p)) for p in paths]
    first, meta = loaded[0]
    for (m, _), p in zip(loaded[1:], paths[1:], strict=True):
        if asdict(m.cfg) != asdict(first.cfg):
            raise ValueError(f"{p} is another architecture ({m.cfg}) than {paths[0]} "
                             f"({first.cfg})")
    states = [m.state_dict() for m, _ in loaded]
    mean = {k: (sum(f * st[k] for f, st in zip(fr, states, strict=True))
                if v.is_floating_point() else v) for k, v in states[0].items()}
    first.load_state_dict(mean)
    out = {k: v for k, v in meta.items() if k not in ("metrics", "command", "train_time_s")}
    out["averaged_from"] = [
        {"path": str(p), "fraction": f, "command": m.get("command"),
         "best": m.get("metrics", {}).get("best")}
        for p, f, (_, m) in zip(paths, fr, loaded, strict=True)
    ]
    return first.eval(), out

