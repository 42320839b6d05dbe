"""Datasets for the U-Net: Labelme JSON, folders of images + PNG masks, YOLO box tiles.

A sample is an RGB uint8 image (H, W, 3) and a binary mask (H, W) uint8 {0, 1}. Augmentation is
OpenCV only; :class:`SegDataset` expands a set x`factor` (the paper's x16: 28 -> 448) with a
deterministic augmentation per (sample, copy), copy 0 being the original.
"""

from __future__ import annotations

import base64
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class Pair:
    """One image file and its mask: a PNG (255 = colony) or YOLO boxes (ellipses drawn)."""

    image: Path
    mask: Path
    kind: str = "png"  # "png" | "yolo"


def list_images(folder: Path) -> list[Path]:
    """Image files directly inside `folder`, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)


def mask_folder_pairs(images: Path, masks: Path) -> list[Pair]:
    """Pairs of images and masks sharing a stem (masks are PNGs, 255 = colony).

    Raises FileNotFoundError when an image has no mask.
    """
    by_stem = {p.stem: p for p in list_images(masks)}
    pairs = []
    for img in list_images(images):
        m = by_stem.get(img.stem)
        if m is None:
            raise FileNotFoundError(f"no mask for {img.name} in {masks}")
        pairs.append(Pair(img, m))
    return pairs


def yolo_pairs(images: Path, labels: Path) -> list[Pair]:
    """Pairs of images and YOLO label files (`class cx cy w h`, normalised) sharing a stem."""
    pairs = []
    for img in list_images(images):
        lab = Path(labels) / f"{img.stem}.txt"
        if lab.is_file():
            pairs.append(Pair(img, lab, "yolo"))
    return pairs


def read_yolo_boxes(path: Path, w: int, h: int) -> np.ndarray:
    """Boxes (N, 4) float as (cx, cy, bw, bh) in pixels of a (w, h) image from a YOLO txt file."""
    rows = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) >= 5:
            _, cx, cy, bw, bh = (float(v) for v in parts[:5])
            rows.append((cx * w, cy * h, bw * w, bh * h))
    return np.asarray(rows, np.float64).reshape(-1, 4)


def boxes_to_mask(boxes: np.ndarray, shape: tuple[int, int], shrink: float = 0.85,
                  gap: bool = False) -> np.ndarray:
    """Mask (H, W) uint8 {0,1} with an ellipse inscribed in each box (cx, cy, bw, bh) [px].

    The ellipse axes are `shrink` times the box: box labels are drawn loosely around colonies.
    gap: cut touching ellipses apart (see :func:`separate`).
    """
    m = np.zeros(shape, np.int32 if gap else np.uint8)
    for i, (cx, cy, bw, bh) in enumerate(boxes):
        axes = (max(1, round(bw * shrink / 2)), max(1, round(bh * shrink / 2)))
        cv2.ellipse(m, (round(cx), round(cy)), axes, 0, 0, 360, i + 1 if gap else 1, -1)
    return separate(m) if gap else m


def separate(labels: np.ndarray) -> np.ndarray:
    """Binary mask (H, W) uint8 {0,1} of instance labels (H, W) with touching instances cut apart.

    Every colony pixel with a differently labelled colony among its 8 neighbours is cleared, so
    colonies that touch are separated by a 2 px gap (the U-Net paper's separation borders): the
    network then learns to draw the contact, and connected components become colonies.
    """
    lf = labels.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    big = np.float32(max(1, int(labels.max())) + 1)
    lmax = cv2.dilate(lf, k)
    lmin = cv2.erode(np.where(labels > 0, lf, big), k)
    inner = (labels > 0) & (lmax <= lf) & (lmin >= lf)
    return inner.astype(np.uint8)


def load_pair(pair: Pair, gap: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a pair: RGB uint8 (H, W, 3) and mask uint8 {0, 1} (H, W) of the same size.

    gap: touching colonies cut apart (see :func:`separate`): box ellipses, and PNG masks that
    have a 16-bit instance label image of the same name in a sibling `instances/` folder (the
    synthetic sets); other masks are read as they are.
    """
    bgr = cv2.imread(str(pair.image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {pair.image}")
    img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    if pair.kind == "yolo":
        return img, boxes_to_mask(read_yolo_boxes(pair.mask, w, h), (h, w), gap=gap)
    inst_path = pair.mask.parent.parent / "instances" / pair.mask.name
    if gap and inst_path.is_file():
        inst = cv2.imread(str(inst_path), cv2.IMREAD_UNCHANGED)
        if inst is not None and inst.shape[:2] == (h, w) and inst.ndim == 2:
            return img, separate(inst.astype(np.int32))
    m = cv2.imread(str(pair.mask), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ValueError(f"cannot read mask {pair.mask}")
    if m.shape != (h, w):
        raise ValueError(f"mask {pair.mask.name} is {m.shape[::-1]}, image is {(w, h)}")
    return img, (m > 127).astype(np.uint8)


COLONY_LABELS = ("colony", "colony*")
"""Labelme labels that are colonies by default: "colony" and any label starting with "colony"."""

IGNORE_LABELS = ("ignore", "dontcare", "dont_care", "don't care")
"""Labelme labels whose shapes become the ignore region: the import writes them to
`ignore/<stem>_ignore.png`, which `vision eval --ignore` leaves out of the pixel figures and the
strict matching. `vision train` does not read them yet: an ignore region is background there."""


class LabelmeError(ValueError):
    """A Labelme file that cannot be imported: unreadable, or a shape with an unknown label."""


def _label_matches(label: str, names: Sequence[str], exact: bool | None = None) -> bool:
    """Whether `label` is one of `names` (case-insensitive; a trailing `*` matches a prefix).

    exact: True, only the names without `*`; False, only the prefixes; None, both.
    """
    lab = label.strip().lower()
    for n in names:
        n = n.strip().lower()
        if n.endswith("*"):
            if exact is not True and lab.startswith(n[:-1]):
                return True
        elif exact is not False and lab == n:
            return True
    return False


def _label_kind(label: str, colony_labels: Sequence[str], ignore_labels: Sequence[str]
                ) -> str | None:
    """"colony", "ignore" or None for a Labelme label.

    An exact name wins over a prefix, so `--ignore-label colony_dust` makes colony_dust an ignore
    region despite the `colony*` default; a label named exactly in both lists is a colony.
    """
    for exact in (True, False):
        if _label_matches(label, colony_labels, exact):
            return "colony"
        if _label_matches(label, ignore_labels, exact):
            return "ignore"
    return None


REGION_SHAPES = ("polygon", "rectangle", "circle")
"""The Labelme shape types that are regions and are drawn into the masks."""


def _draw_shape(target: np.ndarray, shape: dict, json_path: Path) -> None:
    """Fill one Labelme shape (polygon, rectangle, circle) into `target` (H, W) uint8 with 1.

    Raises:
        LabelmeError: a type that is not a region (point, line, linestrip, points), one that is
            not supported (mask), or points that do not fit the type; naming label, type, file.
    """
    label = shape.get("label")
    kind = shape.get("shape_type") or "polygon"
    where = f"{json_path}: shape {label!r} of type {kind!r}"
    if kind not in REGION_SHAPES:
        why = ("is not supported (draw it as a polygon)" if kind == "mask" else
               "is not a region (a colony or ignore shape must be a polygon, rectangle or circle)")
        raise LabelmeError(f"{where} {why}")
    try:
        pts = np.asarray(shape.get("points", []), np.float64)
    except (TypeError, ValueError) as exc:
        raise LabelmeError(f"{where}: points are not a list of [x, y] numbers") from exc
    need = 3 if kind == "polygon" else 2
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all() or (
            len(pts) < need if kind == "polygon" else len(pts) != need):
        raise LabelmeError(f"{where}: needs {'at least ' if kind == 'polygon' else ''}{need} "
                           f"[x, y] points, got {shape.get('points')!r:.80}")
    if kind == "polygon":
        cv2.fillPoly(target, [np.round(pts).astype(np.int32)], 1)
    elif kind == "rectangle":
        (x0, y0), (x1, y1) = np.round(pts).astype(int)
        cv2.rectangle(target, (x0, y0), (x1, y1), 1, -1)
    else:
        (cx, cy), (px, py) = pts
        cv2.circle(target, (round(cx), round(cy)), max(1, round(math.hypot(px - cx, py - cy))),
                   1, -1)


def labelme_read(json_path: Path, colony_labels: Sequence[str] = COLONY_LABELS,
                 ignore_labels: Sequence[str] = IGNORE_LABELS
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Labelme annotation -> (RGB uint8 (H, W, 3), colony mask, ignore mask), masks {0, 1}.

    Shapes whose label matches `colony_labels` are colonies, those matching `ignore_labels` the
    ignore region (a trailing `*` in a name matches any label starting so; case-insensitive; a
    name given exactly wins over a prefix, in either list).
    Any other label is refused: a lab's "bubble" or "dust" drawn as colony, or silently dropped
    as background, would both make wrong training data, so the lab says which it is. Shapes:
    polygon, rectangle, circle (centre + rim point); a colony or ignore shape of another type
    (point, line, linestrip, mask) is refused. The image comes from `imageData`
    (embedded) or else `imagePath` (relative to the JSON file).

    Raises:
        LabelmeError: the JSON or its image (bad base64 `imageData` included) cannot be read,
            `shapes` or a shape's `points` is malformed, a shape is not a region, or a shape has
            another label; the message names the file.
    """
    json_path = Path(json_path)
    try:
        doc = json.loads(json_path.read_text())
    except (OSError, ValueError) as exc:
        raise LabelmeError(f"{json_path}: not a readable Labelme JSON file ({exc})") from exc
    if not isinstance(doc, dict):
        raise LabelmeError(f"{json_path}: not a Labelme JSON file (no object at the top)")
    bgr = None
    if doc.get("imageData"):
        try:
            blob = base64.b64decode(str(doc["imageData"]), validate=True)
        except ValueError as exc:  # binascii.Error
            raise LabelmeError(f"{json_path}: imageData is not valid base64 ({exc})") from exc
        bgr = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise LabelmeError(f"{json_path}: imageData is not an image OpenCV can decode")
    elif doc.get("imagePath"):
        bgr = cv2.imread(str(json_path.parent / str(doc["imagePath"])), cv2.IMREAD_COLOR)
    if bgr is None:
        raise LabelmeError(f"{json_path}: the image could not be read "
                           f"(imagePath {doc.get('imagePath')!r}, no imageData)")
    img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    ignore = np.zeros((h, w), np.uint8)
    shapes = doc.get("shapes") or []
    if not isinstance(shapes, list) or not all(isinstance(sh, dict) for sh in shapes):
        raise LabelmeError(f"{json_path}: `shapes` is not a list of shape objects")
    for shape in shapes:
        label = str(shape.get("label", ""))
        kind = _label_kind(label, colony_labels, ignore_labels)
        if kind == "colony":
            _draw_shape(mask, shape, json_path)
        elif kind == "ignore":
            _draw_shape(ignore, shape, json_path)
        else:
            raise LabelmeError(
                f"{json_path}: shape label {label!r} is neither a colony label "
                f"({', '.join(colony_labels)}) nor an ignore label ({', '.join(ignore_labels)}); "
                "rename it in Labelme or pass --colony-label / --ignore-label")
    return img, mask, ignore


def labelme_to_mask(json_path: Path, colony_labels: Sequence[str] = COLONY_LABELS,
                    ignore_labels: Sequence[str] = IGNORE_LABELS) -> tuple[np.ndarray, np.ndarray]:
    """A Labelme annotation -> (RGB uint8 image (H, W, 3), colony mask uint8 {0,1} (H, W)).

    See :func:`labelme_read` (this drops the ignore mask).
    """
    img, mask, _ = labelme_read(json_path, colony_labels, ignore_labels)
    return img, mask


def import_labelme(src: Path, out: Path, colony_labels: Sequence[str] = COLONY_LABELS,
                   ignore_labels: Sequence[str] = IGNORE_LABELS) -> int:
    """Convert every `*.json` in `src` to `out/images/<stem>.png` + `out/masks/<stem>.png`.

    A file with an ignore region also gets `out/ignore/<stem>_ignore.png` (255 = leave out, the
    convention of the AutoCellSeg set), for `vision eval --ignore`; training (`vision train
    --labelme`, :class:`Pair`) does not read it yet. Every file is read before anything is
    written, so a bad label stops the import without a half-written folder. Returns the number
    of files converted.

    Raises:
        LabelmeError: see :func:`labelme_read`.
    """
    files = sorted(Path(src).glob("*.json"))
    read = [(jp, *labelme_read(jp, colony_labels, ignore_labels)) for jp in files]
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for jp, img, mask, ignore in read:
        cv2.imwrite(str(out / "images" / f"{jp.stem}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "masks" / f"{jp.stem}.png"), mask * 255)
        if ignore.any():
            (out / "ignore").mkdir(exist_ok=True)
            cv2.imwrite(str(out / "ignore" / f"{jp.stem}_ignore.png"), ignore * 255)
    return len(read)


def instance_polygons(labels: np.ndarray) -> list[np.ndarray]:
    """One outline polygon (K, 2) int [px] per instance of `labels` (H, W) int, in label order.

    The outer contour through the boundary pixels' centres, straight runs compressed: filled
    again (`cv2.fillPoly`) it gives back the instance's pixels, holes filled. An instance too thin
    for a 3-point polygon keeps its full contour; a single pixel becomes a 1-px square.
    """
    out: list[np.ndarray] = []
    n = int(labels.max()) if labels.size else 0
    for i in range(1, n + 1):
        m = (labels == i).astype(np.uint8)
        if not m.any():
            continue
        x, y, w, h = cv2.boundingRect(m)
        sub = np.ascontiguousarray(m[y:y + h, x:x + w])
        cs, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        c = max(cs, key=lambda a: len(a)).reshape(-1, 2)
        if len(c) < 3:
            cs, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            c = max(cs, key=lambda a: len(a)).reshape(-1, 2)
        if len(c) < 3:
            u, v = (int(c[0][0]), int(c[0][1]))
            c = np.array([[u, v], [u, v], [u, v]])
        out.append(c + np.array([x, y]))
    return out


LABELME_VERSION = "5.4.1"
"""The Labelme file version written (the JSON layout Labelme 5 reads and writes)."""


def write_labelme(labels: np.ndarray, image_path: Path, json_path: Path,
                  label: str = "colony", copy_image: bool = True) -> int:
    """Write the instances of `labels` (H, W) int as a Labelme JSON file of polygons.

    Each instance becomes one polygon labelled `label`; `imagePath` is the image's name, and the
    image file is copied beside the JSON (when it is not there already) so Labelme opens the pair.
    No `imageData`: the file stays small and the lab's edits stay readable. Returns the number of
    polygons written.
    """
    import shutil

    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    image_path = Path(image_path)
    dest = json_path.parent / image_path.name
    if copy_image and dest.resolve() != image_path.resolve():
        shutil.copyfile(image_path, dest)
    h, w = labels.shape[:2]
    shapes: list[dict[str, Any]] = [
        {"label": label, "points": [[float(u), float(v)] for u, v in poly], "group_id": None,
         "description": "", "shape_type": "polygon", "flags": {}, "mask": None}
        for poly in instance_polygons(labels)]
    doc: dict[str, Any] = {"version": LABELME_VERSION, "flags": {}, "shapes": shapes,
           "imagePath": image_path.name, "imageData": None, "imageHeight": int(h),
           "imageWidth": int(w)}
    json_path.write_text(json.dumps(doc, indent=2))
    return len(shapes)


def split(n: int, val_fraction: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """Seeded split of range(n) into (train, val) index lists; val gets round(n*fraction) >= 1."""
    if n < 2:
        raise ValueError("need at least 2 samples to split")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = min(n - 1, max(1, round(n * val_fraction)))
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def augment(img: np.ndarray, mask: np.ndarray, rng: np.random.Generator
            ) -> tuple[np.ndarray, np.ndarray]:
    """One random augmentation of (RGB (H, W, 3) uint8, mask (H, W) uint8), same size out.

    Rotation (any angle) and scale 0.75-1.33 about a jittered centre, horizontal/vertical
    flips, brightness/contrast/gamma, hue and saturation shifts, colour cast, Gaussian blur,
    sensor noise and JPEG re-encoding.
    """
    h, w = mask.shape
    if rng.random() < 0.5:
        img, mask = img[:, ::-1], mask[:, ::-1]
    if rng.random() < 0.5:
        img, mask = img[::-1], mask[::-1]
    angle = float(rng.uniform(0, 360))
    scale = float(np.exp(rng.uniform(np.log(0.75), np.log(1.33))))
    centre = (w / 2 + rng.uniform(-0.1, 0.1) * w, h / 2 + rng.uniform(-0.1, 0.1) * h)
    mat = cv2.getRotationMatrix2D(centre, angle, scale)
    img = cv2.warpAffine(np.ascontiguousarray(img), mat, (w, h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)
    mask = cv2.warpAffine(np.ascontiguousarray(mask), mat, (w, h), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_REFLECT_101)
    return colour_jitter(img, rng), np.ascontiguousarray(mask)


def colour_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The photometric half of :func:`augment` on an RGB uint8 image (H, W, 3).

    Hue rotation and saturation in HSV, contrast/brightness/gamma and a colour cast, sometimes
    a Gaussian blur, sensor noise and JPEG re-encoding.
    """
    # hue rotation and saturation in HSV (8-bit: hue in 2-degree steps)
    hsv = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2HSV)
    hue_lut = ((np.arange(256) + round(rng.uniform(-25, 25) / 2)) % 180).astype(np.uint8)
    sat_lut = np.clip(np.arange(256) * rng.uniform(0.6, 1.4), 0, 255).astype(np.uint8)
    hsv[..., 0] = hue_lut[hsv[..., 0]]
    hsv[..., 1] = sat_lut[hsv[..., 1]]
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    # contrast, brightness, a colour cast and gamma: one lookup table per channel
    x = np.arange(256, dtype=np.float32) / 255.0
    x = (x - 0.5) * rng.uniform(0.7, 1.3) + 0.5 + rng.uniform(-0.12, 0.12)
    cast = rng.uniform(0.9, 1.1, size=3)
    gamma = rng.uniform(0.75, 1.33)
    lut = np.stack([np.clip(x * c, 0, 1) ** gamma for c in cast], axis=1)  # (256, 3)
    lut8 = (lut * 255 + 0.5).astype(np.uint8).reshape(256, 1, 3)
    f: np.ndarray = cv2.LUT(rgb, lut8).astype(np.float32) / 255.0
    if rng.random() < 0.4:
        sigma = float(rng.uniform(0.3, 1.5))
        f = cv2.GaussianBlur(f, (0, 0), sigma)
    if rng.random() < 0.5:
        f = f + rng.normal(0, rng.uniform(0.005, 0.03), f.shape).astype(np.float32)
    out = (np.clip(f, 0, 1) * 255 + 0.5).astype(np.uint8)
    if rng.random() < 0.3:
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 90))])
        if ok:
            out = np.asarray(cv2.imdecode(enc, cv2.IMREAD_UNCHANGED), np.uint8)
    return np.ascontiguousarray(out)


def zoom(img: np.ndarray, mask: np.ndarray, rng: np.random.Generator,
         z_range: tuple[float, float] = (1.5, 3.0)) -> tuple[np.ndarray, np.ndarray]:
    """Zoom into a random window (1/z of each side), resized back to the same (H, W).

    Makes close-up views (a part of a plate filling the frame, as in the real 100x100 tiles) out
    of whole-plate renders.
    """
    h, w = mask.shape
    z = float(rng.uniform(*z_range))
    cw, ch = max(8, round(w / z)), max(8, round(h / z))
    x = int(rng.integers(0, w - cw + 1))
    y = int(rng.integers(0, h - ch + 1))
    img = cv2.resize(img[y:y + ch, x:x + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    m = cv2.resize(mask[y:y + ch, x:x + cw].astype(np.float32), (w, h),
                   interpolation=cv2.INTER_LINEAR)
    return img, (m >= 0.5).astype(np.uint8)


INK_COLOURS = ((20, 20, 26), (26, 38, 115), (128, 20, 26), (26, 77, 38), (60, 60, 60))
INK_LETTERS = "abcdefghijklmnopqrstuvwxyzABCDEFGHKLMNPRSTE0123456789-/.:#"


def ink(img: np.ndarray, mask: np.ndarray, rng: np.random.Generator, words: int = 0,
        ref_height: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pen writing drawn over the background of a pair: hard negatives (never colony).

    Lids and plate bottoms carry marker labels; their letter loops and dots are colony-sized,
    compact blobs. 1-3 (or `words`) random words in a script, plain or simplex Hershey font,
    0.015-0.07 of the image height tall, strokes 1-4 px, a dark ink colour at 60-95 % opacity,
    mostly near the middle of the frame, at any angle, plus sometimes a few dots. Colony pixels
    (the mask grown by 1 px) are left untouched so the mask stays true. Same (H, W) out.
    `ref_height`: the height [px] the letter sizes refer to, when `img` is a crop of a larger
    view (default: the image's own height).
    """
    h, w = mask.shape
    ref_h = float(ref_height or h)
    layer = np.zeros((h, w), np.uint8)
    fonts = (cv2.FONT_HERSHEY_SCRIPT_SIMPLEX, cv2.FONT_HERSHEY_SCRIPT_COMPLEX,
             cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_SIMPLEX)
    for _ in range(words or int(rng.integers(1, 4))):
        n = int(rng.integers(2, 9))
        word = "".join(INK_LETTERS[int(i)] for i in rng.integers(0, len(INK_LETTERS), n))
        font = fonts[int(rng.integers(0, len(fonts)))]
        scale = float(rng.uniform(0.015, 0.07)) * ref_h / 22.0
        thick = int(rng.integers(1, 5))
        (tw, th), base = cv2.getTextSize(word, font, scale, thick)
        patch = np.zeros((th + base + 2 * thick + 2, tw + 2 * thick + 2), np.uint8)
        cv2.putText(patch, word, (thick, th + thick), font, scale, 255, thick, cv2.LINE_AA)
        cx = float(np.clip(rng.normal(w / 2, w / 4), 0, w))  # mostly over the plate
        cy = float(np.clip(rng.normal(h / 2, h / 4), 0, h))
        mat = cv2.getRotationMatrix2D((patch.shape[1] / 2, patch.shape[0] / 2),
                                      float(rng.uniform(0, 360)), 1.0)
        mat[0, 2] += cx - patch.shape[1] / 2
        mat[1, 2] += cy - patch.shape[0] / 2
        np.maximum(layer, cv2.warpAffine(patch, mat, (w, h), flags=cv2.INTER_LINEAR), out=layer)
    for _ in range(int(rng.integers(0, 4))):  # dots and short dashes
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(layer, p0, int(rng.integers(1, 5)), 255, -1, cv2.LINE_AA)
    keep = cv2.dilate(mask, np.ones((3, 3), np.uint8)) > 0
    a = layer.astype(np.float32) / 255.0 * float(rng.uniform(0.6, 0.95))
    a[keep] = 0
    colour = np.asarray(INK_COLOURS[int(rng.integers(0, len(INK_COLOURS)))], np.float32)
    colour = np.clip(colour * rng.uniform(0.7, 1.3), 0, 255)
    out = img.astype(np.float32) * (1 - a[..., None]) + colour * a[..., None]
    return np.ascontiguousarray(np.clip(out + 0.5, 0, 255).astype(np.uint8)), mask


def fit_pair(img: np.ndarray, mask: np.ndarray, max_wh: tuple[int, int]
             ) -> tuple[np.ndarray, np.ndarray]:
    """Scale a pair to fit inside `max_wh` keeping the aspect ratio (the inference rule)."""
    from colonypick.services.vision.preprocess import fit_size

    h, w = mask.shape
    nw, nh, s = fit_size(w, h, max_wh)
    if (nw, nh) == (w, h):
        return img, mask
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    img = cv2.resize(img, (nw, nh), interpolation=interp)
    # area-resize the mask then threshold: small colonies survive as in the image
    mf = cv2.resize(mask.astype(np.float32), (nw, nh), interpolation=interp)
    return img, (mf >= 0.5).astype(np.uint8)


class SegDataset:
    """A torch-style dataset of (image (3, h, w) float32 [0,1], mask (1, h, w) float32 {0,1}).

    Each pair is loaded once, scaled to fit `input_wh` (the inference rule), and cached. Index
    i maps to pair i // factor and augmentation copy i % factor (copy 0 is the original), with
    a seed fixed per (pair, copy, epoch) so a run is reproducible. A `zoom_fraction` of the
    augmented copies of mask-labelled images first zoom in x1.5-3 (see :func:`zoom`). A random
    crop of `crop` (w, h) is taken when given (pad by reflection when the image is smaller).
    An `ink_fraction` of the augmented copies (any kind) get pen writing drawn on their
    background first (see :func:`ink`). `gap`: touching colonies cut apart in the targets
    (see :func:`load_pair`). With a crop, augmented copies are warped straight into the crop
    window (see :meth:`_augmented_crop`), a `focus` share of them centred on a colony. Whole
    images (no crop) are padded to multiples of `pad_multiple` (the model's).
    """

    def __init__(self, pairs: Sequence[Pair], input_wh: tuple[int, int], factor: int = 16,
                 crop: tuple[int, int] | None = None, seed: int = 0, augment_copies: bool = True,
                 zoom_fraction: float = 0.0, ink_fraction: float = 0.0, gap: bool = False,
                 focus: float = 0.5, pad_multiple: int = 16) -> None:
        self.pairs = list(pairs)
        self.input_wh = input_wh
        self.factor = max(1, factor)
        self.crop = crop
        self.seed = seed
        self.epoch = 0
        self.augment_copies = augment_copies
        self.zoom_fraction = zoom_fraction
        self.ink_fraction = ink_fraction
        self.gap = gap
        self.focus = focus
        self.pad_multiple = pad_multiple
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._fg: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.pairs) * self.factor

    def preload(self) -> None:
        """Decode and scale every pair now (before forking loader workers)."""
        for k in range(len(self.pairs)):
            self._load(k)

    def _load(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._cache:
            img, mask = load_pair(self.pairs[k], self.gap)
            self._cache[k] = fit_pair(img, mask, self.input_wh)
        return self._cache[k]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        import torch

        k, copy = divmod(i, self.factor)
        img, mask = self._load(k)
        rng = np.random.default_rng([self.seed, k, copy, self.epoch])
        augmented = bool(copy and self.augment_copies)
        if augmented and self.crop is not None:
            img, mask = self._augmented_crop(k, img, mask, rng)
        elif augmented:
            # zoom only whole-plate renders (PNG masks); box tiles are close-ups already
            if self.pairs[k].kind == "png" and rng.random() < self.zoom_fraction:
                img, mask = zoom(img, mask, rng)
            if self.ink_fraction > 0 and rng.random() < self.ink_fraction:
                img, mask = ink(img, mask, rng)
            img, mask = augment(img, mask, rng)
        elif self.crop is not None:
            img, mask = _random_crop(img, mask, self.crop, rng)
        if self.crop is None:
            img, mask = _pad_to(img, mask, self.pad_multiple)
        x = np.ascontiguousarray(img.transpose(2, 0, 1), np.float32) * np.float32(1 / 255)
        y = np.ascontiguousarray(mask[None], np.float32)
        return torch.from_numpy(x), torch.from_numpy(y)

    def _augmented_crop(self, k: int, img: np.ndarray, mask: np.ndarray,
                        rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """An augmented `crop` window of pair `k`, made cheaply.

        The same augmentations as :func:`augment` (and :func:`zoom`, :func:`ink`), with the
        geometry done by one warp that computes only the crop's pixels and the colour work done
        on the crop, not on the whole image. A `focus` share of the windows is centred on a
        random colony pixel, so small colonies (a few % of a plate's pixels) are seen often
        enough to be learnt.
        """
        h, w = mask.shape
        cw, ch = self.crop  # type: ignore[misc]
        fg = self._colony_pixels(k, mask)
        if len(fg) and rng.random() < self.focus:
            v, u = divmod(int(fg[int(rng.integers(0, len(fg)))]), w)
            centre = (u + rng.uniform(-0.3, 0.3) * cw, v + rng.uniform(-0.3, 0.3) * ch)
        else:
            centre = (rng.uniform(0, w), rng.uniform(0, h))
        scale = float(np.exp(rng.uniform(np.log(0.75), np.log(1.33))))
        z = 1.0
        if self.pairs[k].kind == "png" and rng.random() < self.zoom_fraction:
            z = float(rng.uniform(1.5, 3.0))
        mat = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])),
                                      float(rng.uniform(0, 360)), scale * z)
        mat[0, 2] += cw / 2 - centre[0]
        mat[1, 2] += ch / 2 - centre[1]
        out = cv2.warpAffine(img, mat, (cw, ch), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REFLECT_101)
        m = cv2.warpAffine(mask, mat, (cw, ch), flags=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_REFLECT_101)
        if rng.random() < 0.5:
            out, m = out[:, ::-1], m[:, ::-1]
        if rng.random() < 0.5:
            out, m = out[::-1], m[::-1]
        out, m = np.ascontiguousarray(out), np.ascontiguousarray(m)
        if self.ink_fraction > 0 and rng.random() < self.ink_fraction:
            out, m = ink(out, m, rng, ref_height=h * scale * z)
        return colour_jitter(out, rng), m

    def _colony_pixels(self, k: int, mask: np.ndarray) -> np.ndarray:
        if k not in self._fg:
            self._fg[k] = np.flatnonzero(mask.ravel()).astype(np.int32)
        return self._fg[k]


def _pad_to(img: np.ndarray, mask: np.ndarray, multiple: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad a pair at the bottom/right by edge replication to multiples of `multiple`."""
    h, w = mask.shape
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        img = cv2.copyMakeBorder(img, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
        mask = cv2.copyMakeBorder(mask, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    return img, mask


def _random_crop(img: np.ndarray, mask: np.ndarray, crop: tuple[int, int],
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random (w, h) = `crop` window of a pair, reflect-padded when the pair is smaller."""
    cw, ch = crop
    h, w = mask.shape
    if h < ch or w < cw:
        py, px = max(0, ch - h), max(0, cw - w)
        img = cv2.copyMakeBorder(img, 0, py, 0, px, cv2.BORDER_REFLECT_101)
        mask = cv2.copyMakeBorder(mask, 0, py, 0, px, cv2.BORDER_REFLECT_101)
        h, w = mask.shape
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    return img[y:y + ch, x:x + cw], mask[y:y + ch, x:x + cw]


def describe(pairs: Sequence[Pair]) -> dict[str, object]:
    """A short description of a set of pairs for the checkpoint (folders and counts)."""
    folders: dict[str, int] = {}
    for p in pairs:
        key = f"{p.kind}:{p.image.parent}"
        folders[key] = folders.get(key, 0) + 1
    return {"n": len(pairs), "folders": folders}
