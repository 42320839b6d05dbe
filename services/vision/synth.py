"""Synthetic plate dataset writer (`colonypick vision synth --out DIR --n N --seed S`).

Layout written under `out_dir`:

- `images/<stem>.png`: RGB photo (8-bit PNG of the rendered, JPEG-artefacted frame);
- `masks/<stem>.png`: 8-bit mask, 255 = colony, 0 elsewhere;
- `instances/<stem>.png`: 16-bit label image, 0 = background, 1..N = colonies;
- `manifest.json`: one entry per image (stem, seed, colony count, agar, layout) plus the arguments.

The renderer is `colonypick.sim` (the simulated camera draws with the same code). Image `i` is
rendered from seed `seed * 1_000_003 + i`, so any single image can be reproduced alone and the
dataset is identical for a given seed whatever `workers` is.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from colonypick.services.vision.defaults import RENDER_SIZE

logger = logging.getLogger(__name__)


def image_seed(seed: int, index: int) -> int:
    """The render seed of image `index` of a dataset generated with `seed`."""
    return (int(seed) * 1_000_003 + int(index)) % (2**63)


def _write_one(args: tuple[str, int, int, tuple[int, int]]) -> dict[str, Any]:
    import cv2
    import numpy as np

    from colonypick.sim.synthetic import render_sample

    out, seed, index, size = args
    root = Path(out)
    s = image_seed(seed, index)
    rgb, inst, meta = render_sample(s, size)
    stem = f"synth_{seed}_{index:06d}"
    cv2.imwrite(str(root / "images" / f"{stem}.png"), np.ascontiguousarray(rgb[..., ::-1]))
    cv2.imwrite(str(root / "masks" / f"{stem}.png"), ((inst > 0) * 255).astype(np.uint8))
    cv2.imwrite(str(root / "instances" / f"{stem}.png"), inst)
    meta["stem"] = stem
    meta["render_seed"] = s
    return meta


def generate(
    out_dir: Path,
    n: int,
    seed: int,
    size: tuple[int, int] = RENDER_SIZE,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> None:
    """Render `n` synthetic plates with exact masks and instance labels into `out_dir`.

    Args:
        out_dir: output folder (created; existing files with the same stems are overwritten).
        n: number of images.
        seed: dataset seed; the same seed always gives the same images.
        size: (width, height) of the images [px].
        workers: processes to render with (1 = in this process).
        progress: called with the number of images finished so far (e.g. a tqdm update).

    Raises:
        ValueError: if n < 0 or the size is not positive.
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    if size[0] <= 0 or size[1] <= 0:
        raise ValueError("size must be positive")
    root = Path(out_dir)
    for sub in ("images", "masks", "instances"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    jobs = [(str(root), int(seed), i, (int(size[0]), int(size[1]))) for i in range(n)]
    t0 = time.perf_counter()
    entries: list[dict[str, Any]] = []
    if workers <= 1 or n < 2:
        for j in jobs:
            entries.append(_write_one(j))
            if progress is not None:
                progress(len(entries))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for e in pool.imap(_write_one, jobs, chunksize=4):
                entries.append(e)
                if progress is not None:
                    progress(len(entries))
    dt = time.perf_counter() - t0
    manifest = {
        "generator": "colonypick.sim.synthetic",
        "seed": int(seed),
        "n": int(n),
        "size": [int(size[0]), int(size[1])],
        "seconds": round(dt, 3),
        "images": entries,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    logger.info("wrote %d synthetic plates to %s in %.1f s", n, root, dt)
