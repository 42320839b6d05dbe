"""The run record: `runs/<id>/report.md` and `report.html`, for people.

It holds the captured image and its overlay, the planned and reached points on a plot, a table of
every pick (with its destination well and its error in mm when scored), the plate map and the
time spent per phase. `run.json`, `picks.csv` (the journal export) and `plate_map.csv` are
written beside it (`record.py` has the plate map and the HTML page). The orchestrator writes the
record when a run ends; `colonypick report RUN_ID` rebuilds it from the journal at any time.

Millimetres and degrees appear only here, for people; the journal stays in SI units.
"""

from __future__ import annotations

import logging
import math
import shutil
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from colonypick.services.orchestrator.config import DestinationConfig
from colonypick.services.orchestrator.journal import Journal, PickRecord
from colonypick.services.orchestrator.record import (
    draw_plate_maps,
    plate_map_csv,
    plate_maps,
    write_html,
)

logger = logging.getLogger(__name__)


@dataclass
class ScoredPick:
    """The sim score of one pick: the scene colony it aimed at and the tip's error [m]."""

    colony_id: int
    scene_colony: int | None
    error_m: float
    inside: bool


@dataclass
class Outline:
    """A colony outline to draw: (N, 2) points (x, y) in base [m]."""

    scene_colony: int
    xy: np.ndarray


def cycle_s(pick: PickRecord) -> float | None:
    """Wall time of one pick, start to finish [s] (None while unfinished)."""
    if pick.started_s is None or pick.finished_s is None:
        return None
    return pick.finished_s - pick.started_s


def _project(camera_info: dict[str, Any], points: Sequence[Sequence[float]]) -> np.ndarray | None:
    """Pixels of base points in the captured image, from the stored intrinsics and camera pose."""
    from colonypick.schemas.camera import CameraIntrinsics
    from colonypick.services.common.geometry import PinholeCamera

    if not points or "intrinsics" not in camera_info or "base_T_camera" not in camera_info:
        return None
    cam = PinholeCamera.from_intrinsics(CameraIntrinsics.model_validate(camera_info["intrinsics"]))
    return cam.project(np.asarray(points, dtype=float), np.asarray(camera_info["base_T_camera"]))


def draw_overlay(journal: Journal, run_id: str, out: Path) -> Path | None:
    """The captured image with every detection and every reached tip point drawn on it.

    Green circle: planned pick point; red cross: not pickable; magenta cross: not selected by
    the run's selection (docs/architecture.md, Selection); blue dot: where the tip landed
    (reprojected through the same camera model). Returns the PNG path, or None without an image.
    """
    import cv2

    run = journal.run(run_id)
    if not run.image_path or not Path(run.image_path).exists():
        return None
    img = cv2.imread(run.image_path, cv2.IMREAD_COLOR)
    if img is None:
        return None
    picks = {p.colony_id: p for p in journal.picks(run_id)}
    for d in journal.detections(run_id):
        u, v = round(d.pick_u), round(d.pick_v)
        p = picks.get(d.colony_id)
        if not d.pickable:
            unselected = (d.reason or "").startswith("not selected")
            cross = (230, 0, 230) if unselected else (0, 0, 230)  # BGR: magenta, red
            cv2.drawMarker(img, (u, v), cross, cv2.MARKER_TILTED_CROSS, 10, 2)
            continue
        color = (0, 200, 0) if p is not None and p.outcome == "picked" else (0, 160, 255)
        cv2.circle(img, (u, v), 7, color, 1, cv2.LINE_AA)
        cv2.putText(
            img, str(d.colony_id), (u + 8, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35, color, 1,
            cv2.LINE_AA,
        )  # fmt: skip
    reached = [p.reached_point for p in picks.values() if p.reached_point]
    uv = _project(run.camera_info or {}, reached)
    if uv is not None:
        for u, v in uv:
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(img, (round(u), round(v)), 2, (255, 80, 0), -1, cv2.LINE_AA)
    path = out / "overlay.png"
    cv2.imwrite(str(path), img)
    return path


def plot_points(
    journal: Journal, run_id: str, out: Path, outlines: Sequence[Outline] = ()
) -> Path | None:
    """Planned targets and reached tip points in the base frame (mm), with colony outlines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = [p for p in journal.picks(run_id) if p.target is not None]
    if not picks:
        return None
    fig, ax = plt.subplots(figsize=(6.5, 6.5), dpi=110)
    for o in outlines:
        xy = np.vstack([o.xy, o.xy[:1]]) * 1000
        ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=0.8)
    t = np.array([p.target for p in picks]) * 1000
    ax.scatter(t[:, 0], t[:, 1], marker="+", s=60, c="tab:green", label="planned target")
    r = [p.reached_point for p in picks if p.reached_point]
    if r:
        ra = np.array(r) * 1000
        ax.scatter(ra[:, 0], ra[:, 1], marker=".", s=30, c="tab:blue", label="reached (FK)")
    for p in picks:
        assert p.target is not None
        ax.annotate(str(p.colony_id), (p.target[0] * 1000, p.target[1] * 1000), fontsize=6,
                    xytext=(3, 3), textcoords="offset points")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x in base [mm]")
    ax.set_ylabel("y in base [mm]")
    ax.set_title(f"run {run_id}: planned vs reached")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    path = out / "points.png"
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


#: The error plot's arrows are drawn this many times their true length at most (less when a
#: panel's longest would reach past a quarter of the dish; the panel's title says its gain).
ERROR_ARROW_GAIN = 10.0


def draw_error_field(
    panels: Sequence[tuple[str, Sequence[Sequence[float]]]],
    outlines: Sequence[Outline],
    dish: tuple[float, float, float],
    path: Path,
) -> Path:
    """`error_field.png`: the pick error over the plate, one panel per pass (OpenCV, no pyplot).

    Each panel is titled by its name and mean error; an arrow per pick goes from the planned
    point to where the tip really went, magnified (`ERROR_ARROW_GAIN`, the title says), by its
    length (green below 0.5 mm, orange below 1.5 mm, red above); `dish` is (x, y, radius) [m] in
    base, `outlines` the true colonies (grey), `panels` (name, [(x, y, dx, dy) [m], ...]).
    """
    import cv2

    size, margin, title_h = 460, 20, 44
    cx, cy, r = dish
    scale = (size / 2 - margin) / max(r, 1e-3)  # px per m

    def px(x: float, y: float) -> tuple[int, int]:  # base y up on the page
        return round(size / 2 + (x - cx) * scale), round(title_h + size / 2 - (y - cy) * scale)

    font = cv2.FONT_HERSHEY_SIMPLEX
    imgs = []
    for name, vecs in panels:
        longest = max((math.hypot(v[2], v[3]) for v in vecs), default=0.0)
        gain = next((g for g in (ERROR_ARROW_GAIN, 5.0, 2.0) if longest * g <= r / 4), 1.0)
        img = np.full((title_h + size, size, 3), 255, np.uint8)
        cv2.circle(img, px(cx, cy), round(r * scale), (150, 150, 150), 1, cv2.LINE_AA)
        for o in outlines:
            pts = np.array([px(float(x), float(y)) for x, y in o.xy], np.int32)
            cv2.polylines(img, [pts], True, (200, 200, 200), 1, cv2.LINE_AA)
        errs = []
        for x, y, dx, dy in vecs:
            e_mm = math.hypot(dx, dy) * 1000
            errs.append(e_mm)
            colour = (0, 160, 0) if e_mm < 0.5 else (0, 140, 255) if e_mm < 1.5 else (0, 0, 220)
            a = px(x, y)
            b = px(x + dx * gain, y + dy * gain)
            cv2.circle(img, a, 2, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.arrowedLine(img, a, b, colour, 2, cv2.LINE_AA,
                            tipLength=min(0.3, 8 / max(1.0, math.dist(a, b))))  # fmt: skip
        mean = f"{sum(errs) / len(errs):.2f} mm" if errs else "no picks"
        cv2.putText(img, f"{name} (base x right, y up)", (8, 18), font, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
        cv2.putText(img, f"mean target error {mean}, arrows x{gain:g}", (8, 36),
                    font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)  # fmt: skip
        imgs.append(img)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack(imgs) if imgs else np.full((10, 10, 3), 255, np.uint8))
    return path


def _mm(v: float | None, nd: int = 2) -> str:
    return "" if v is None else f"{v * 1000:.{nd}f}"


def write_report(
    journal: Journal,
    run_id: str,
    runs_dir: str | Path = "runs",
    scores: Sequence[ScoredPick] = (),
    outlines: Sequence[Outline] = (),
    figures: dict[str, Any] | None = None,
    layouts: Mapping[str, DestinationConfig] | None = None,
    out: str | Path | None = None,
) -> Path:
    """Write `runs/<id>/report.md` and `report.html` (and the images, CSVs and run.json).

    Args:
        journal: the station journal.
        run_id: the run to report.
        runs_dir: where the run folders live.
        scores: optional sim scores per colony (the demo computes them from the scene).
        outlines: optional colony outlines in base [m] for the plot.
        figures: optional summary figures to list at the top (the demo's JSON).
        layouts: the station config's destinations (a dish's grid for the plate map).
        out: the folder to write into (default `runs_dir/<id>`); the captured image is copied
            there when it lies elsewhere, so the record stands alone.

    Returns:
        The path of report.md.
    """
    run = journal.run(run_id)  # JournalError for an unknown run, before anything is written
    out = Path(out) if out is not None else Path(runs_dir) / run_id
    out.mkdir(parents=True, exist_ok=True)
    if run.image_path and Path(run.image_path).is_file():
        image = Path(run.image_path)
        if image.resolve().parent != out.resolve():
            shutil.copy2(image, out / image.name)
    counts = journal.counts(run_id)
    picks = journal.picks(run_id)
    by_score = {s.colony_id: s for s in scores}
    journal.export_json(run_id, out / "run.json")
    journal.export_csv(run_id, out / "picks.csv")
    overlay = draw_overlay(journal, run_id, out)
    plot = plot_points(journal, run_id, out, outlines)
    maps = plate_maps(journal, run_id, layouts)
    (out / "plate_map.csv").write_text(plate_map_csv(maps))
    plate_png = draw_plate_maps(maps, out / "plate_map.png")
    write_html(
        journal, run_id, out, maps=maps, overlay=overlay, plate_map=plate_png, points=plot,
        errors_m={s.colony_id: s.error_m for s in scores}, figures=figures,
    )  # fmt: skip

    lines = [f"# colonypick run {run_id}", ""]
    lines += [
        f"- station: `{run.station}`; state: **{run.state}**; {run.message or ''}",
        f"- colonies found: {counts['found']}, pickable: {counts['pickable']}, planned: "
        f"{counts['planned']}, picked: {counts['picked']}, failed: {counts['failed']}, "
        f"skipped: {counts['skipped']}",
    ]
    if run.finished_s is not None:
        wall = run.finished_s - run.created_s
        line = f"- run time (request to done): {wall:.1f} s"
        if counts["picked"]:
            per = wall / counts["picked"]
            line += f", {per:.2f} s per picked colony overall ({3600 / per:.0f} colonies/h)"
        lines.append(line)
    if figures:
        lines += ["", "## Figures", "", "| figure | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in figures.items()]
    lines += ["", "## Image", ""]
    if run.image_path:
        lines.append(f"![captured image]({Path(run.image_path).name})")
    if overlay:
        lines += [
            "",
            "Overlay: green circle = picked colony's pick point, orange = planned but not picked, "
            "red cross = not pickable, blue dot = where the tip landed (FK of the reached joints, "
            "reprojected).",
            "",
            f"![overlay]({overlay.name})",
        ]
    if plot:
        lines += ["", "## Planned vs reached", "", f"![points]({plot.name})"]
    if plate_png:
        lines += ["", "## Destination", "", f"![plate map]({plate_png.name})"]
    lines += [
        "",
        "## Picks",
        "",
        "| # | colony | outcome | destination | well | target x,y,z [mm] | reached x,y,z [mm] "
        "| error [mm] | inside | compute [ms] | cycle [s] | reason |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in picks:
        s = by_score.get(p.colony_id)
        tgt = ", ".join(_mm(v, 1) for v in p.target) if p.target else ""
        rch = ", ".join(_mm(v, 1) for v in p.reached_point) if p.reached_point else ""
        cyc = cycle_s(p)
        lines.append(
            f"| {p.order_idx + 1} | {p.colony_id} | {p.outcome or p.phase} | "
            f"{p.destination or ''} | {p.well or ''} | {tgt} | {rch} | "
            f"{_mm(s.error_m, 3) if s else ''} | {('yes' if s.inside else 'no') if s else ''} | "
            f"{'' if p.compute_s is None else f'{p.compute_s * 1000:.1f}'} | "
            f"{'' if cyc is None else f'{cyc:.2f}'} | {p.reason or ''} |"
        )
    unpicked = [d for d in journal.detections(run_id) if not d.pickable]
    if unpicked:
        lines += ["", "Not pickable: " + ", ".join(f"{d.colony_id} ({d.reason})" for d in unpicked)]
    lines += [
        "",
        "## Time per phase",
        "",
        "| phase | total [s] | per pick median [s] |",
        "|---|---|---|",
    ]
    for name, secs in run.phase_times.items():
        lines.append(f"| {name} | {secs:.2f} | |")
    phases = sorted({k for p in picks for k in p.phase_times})
    for name in phases:
        vals = [p.phase_times[name] for p in picks if name in p.phase_times]
        lines.append(f"| {name} | {sum(vals):.2f} | {statistics.median(vals):.3f} |")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    logger.info("run record written to %s", out)
    return path
