"""Camera calibration from checkerboard photos (`colonypick camera calibrate`).

Writes `colonypick.schemas.camera.CameraIntrinsics` as JSON (or YAML when the file ends in
.yaml/.yml); the camera service puts it in every frame header and the orchestrator
back-projects with it.
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N803, N806

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from colonypick.schemas.camera import CameraIntrinsics
from colonypick.services.common.geometry import HandEyeCorrection, PinholeCamera

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class CalibrationError(ValueError):
    """Too few usable checkerboard views, inconsistent image sizes, or a bad pattern."""


@dataclass
class CalibrationResult:
    """Intrinsics and how they were found."""

    intrinsics: CameraIntrinsics
    rms_px: float
    used: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    per_view_rms_px: list[float] = field(default_factory=list)


def parse_pattern(text: str) -> tuple[int, int]:
    """`9x6` -> (9, 6) inner corners (columns, rows)."""
    try:
        a, b = text.lower().split("x")
        cols, rows = int(a), int(b)
    except ValueError as exc:
        raise CalibrationError(f"pattern must look like 9x6, got {text!r}") from exc
    if cols < 2 or rows < 2:
        raise CalibrationError("a pattern needs at least 2x2 inner corners")
    return cols, rows


def find_corners(gray: NDArray[np.uint8], pattern: tuple[int, int]) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners (N, 1, 2) of a checkerboard in a grey image, or None."""
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, pts = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not ok or pts is None:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    pts = cv2.cornerSubPix(gray, pts, (5, 5), (-1, -1), crit)
    return np.asarray(pts, dtype=np.float32)


def calibrate_images(
    images: Sequence[tuple[str, NDArray[np.uint8]]],
    pattern: tuple[int, int],
    square_m: float,
    min_views: int = 5,
) -> CalibrationResult:
    """Calibrate from (name, image) pairs (grey (H, W) or RGB (H, W, 3) uint8).

    Args:
        images: the photos.
        pattern: inner corners (columns, rows).
        square_m: side of one square [m].
        min_views: fewest views with a detected board.

    Raises:
        CalibrationError: sizes differ, or fewer than `min_views` boards found.
    """
    import cv2

    if square_m <= 0:
        raise CalibrationError("square size must be positive")
    cols, rows = pattern
    obj = np.array(
        [(i * square_m, j * square_m, 0.0) for j in range(rows) for i in range(cols)], np.float32
    )
    obj_pts, img_pts, used, rejected = [], [], [], []
    size: tuple[int, int] | None = None
    for name, img in images:
        gray = np.asarray(img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), np.uint8)
        s = (gray.shape[1], gray.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"{name} is {s[0]}x{s[1]}, the others {size[0]}x{size[1]}")
        pts = find_corners(gray, pattern)
        if pts is None:
            rejected.append(name)
            logger.info("no %dx%d board in %s", cols, rows, name)
            continue
        obj_pts.append(obj)
        img_pts.append(pts)
        used.append(name)
    if size is None or len(used) < min_views:
        raise CalibrationError(
            f"found the {cols}x{rows} board in {len(used)} of {len(images)} images; "
            f"need at least {min_views}"
        )
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    per_view = []
    for o, p, r, t in zip(obj_pts, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - p) ** 2, axis=2)))))
    d = [float(v) for v in np.asarray(dist).ravel()[:5]]
    intr = CameraIntrinsics(
        width=size[0],
        height=size[1],
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        dist=d,
        rms_px=float(rms),
    )
    return CalibrationResult(intr, float(rms), used, rejected, per_view)


def read_images(folder: str | Path) -> list[tuple[str, NDArray[np.uint8]]]:
    """Every decodable image of a folder as (name, grey image), in name order."""
    import cv2

    out = []
    for p in sorted(Path(folder).iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if g is None:
            logger.warning("cannot decode %s", p)
            continue
        out.append((p.name, np.asarray(g, np.uint8)))
    return out


def save_intrinsics(intr: CameraIntrinsics, path: str | Path) -> None:
    """Write intrinsics as JSON, or YAML for .yaml/.yml."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        p.write_text(yaml.safe_dump(intr.model_dump(), sort_keys=False))
    else:
        p.write_text(intr.model_dump_json(indent=2))


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read intrinsics written by `save_intrinsics` (JSON or YAML).

    Raises:
        CalibrationError: if the file is missing or not valid intrinsics.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CalibrationError(f"cannot read intrinsics {p}: {exc}") from exc
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            return CameraIntrinsics.model_validate(yaml.safe_load(text))
        return CameraIntrinsics.model_validate(json.loads(text))
    except ValueError as exc:
        raise CalibrationError(f"invalid intrinsics in {p}: {exc}") from exc


@dataclass
class HandEyeResult:
    """A hand-eye correction and the error it removes, measured on the board's corners."""

    correction: HandEyeCorrection
    error_before_m: float
    error_after_m: float
    corners: int


def board_points_base(
    pattern: tuple[int, int], square_m: float, base_T_board: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Inner corners (cols * rows, 3) of a board in base [m], row by row (OpenCV's order).

    The board frame has its origin at the first inner corner, x along the columns, y along the
    rows and z out of the board's face.
    """
    cols, rows = pattern
    pts = np.array([(i * square_m, j * square_m, 0.0) for j in range(rows) for i in range(cols)])
    return np.asarray(pts @ base_T_board[:3, :3].T + base_T_board[:3, 3], dtype=np.float64)


def hand_eye_from_board(
    camera: PinholeCamera,
    base_T_camera: NDArray[np.float64],
    image: NDArray[np.uint8],
    pattern: tuple[int, int],
    square_m: float,
    base_T_board: NDArray[np.float64],
) -> HandEyeResult:
    """Measure and correct the camera pose from a checkerboard lying at a known place.

    Args:
        camera: calibrated intrinsics.
        base_T_camera: (4, 4) camera pose from FK at the joints of the photo.
        image: the photo, grey (H, W) or RGB (H, W, 3) uint8.
        pattern: inner corners (columns, rows).
        square_m: square side [m].
        base_T_board: (4, 4) where the board lies in base (origin at its first inner corner).

    Returns:
        The correction and the RMS distance on the board plane between the known corners and
        the back-projected detected corners, before and after it [m].

    Raises:
        CalibrationError: the board is not found.
    """
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    gray = np.asarray(gray, dtype=np.uint8)
    pts = find_corners(gray, pattern)
    if pts is None:
        raise CalibrationError(f"no {pattern[0]}x{pattern[1]} board in the image")
    uv = pts.reshape(-1, 2).astype(np.float64)
    P = board_points_base(pattern, square_m, base_T_board)
    # OpenCV lists the corners of the (symmetric) grid from any corner, sometimes mirrored:
    # take the one of the four orders that fits the FK pose
    expect = camera.project(P, base_T_camera)
    cols, rows = pattern
    grid = uv.reshape(rows, cols, 2)
    orders = [grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1]]
    errs = [float(np.nanmean(np.linalg.norm(expect - g.reshape(-1, 2), axis=1))) for g in orders]
    uv = np.ascontiguousarray(orders[int(np.argmin(errs))].reshape(-1, 2))
    n = np.asarray(base_T_board[:3, 2], dtype=np.float64)
    p0 = np.asarray(base_T_board[:3, 3], dtype=np.float64)

    def rms(T: NDArray[np.float64]) -> float:
        seen = camera.backproject_to_plane(uv, T, p0, n)
        return float(np.sqrt(np.mean(np.sum((seen - P) ** 2, axis=1))))

    before = rms(base_T_camera)
    corr = HandEyeCorrection.estimate(camera, base_T_camera, P, uv)
    after = rms(corr.apply(base_T_camera))
    corr.rms_error_m = after
    return HandEyeResult(corr, before, after, len(uv))
