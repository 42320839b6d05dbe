"""The parts of a run record beyond the Markdown report: the plate map and the HTML page.

A run folder `runs/<id>/` holds, besides `report.md` (see `report.py`):

- `report.html`: the same record for a browser (plate photo with the overlay, every colony with
  what it measured and why it was or was not selected, every pick with its destination well, the
  plate map), one self-contained page beside its images; user text (plate names, reasons) is
  escaped by Jinja2's autoescape;
- `plate_map.png`: each destination plate the run used, as the lab sees it (8 x 12 wells, or the
  dish's spots), its used wells filled with a colour per source plate, this run's wells ringed;
- `plate_map.csv`: the same as a grid: one row per plate row (A..H), one column per plate column
  (1..12), a cell `SOURCE:COLONY` for a used well (the source plate's name and the colony's id),
  with `@RUN` appended when two runs of the same source name share the plate.

The plates come from the journal's `wells` table, so wells that other runs filled on the same
physical plate show too: the map is the plate on the bench, not only this run.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from colonypick.services.orchestrator.config import DestinationConfig
from colonypick.services.orchestrator.journal import Journal, WellRecord

ROW_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"

# colours per source plate (BGR for OpenCV; the HTML uses the same as hex), colour-blind safe
PALETTE_BGR = [
    (178, 114, 0), (0, 159, 230), (115, 158, 0), (66, 228, 240), (167, 121, 204),
    (0, 94, 213), (233, 180, 86), (0, 0, 0),
]  # fmt: skip


@dataclass
class PlateWell:
    """One used well of a plate map."""

    well: str
    row: int
    col: int
    run_id: str
    colony_id: int
    source: str  # the source plate's name (`RunRequest.plate` of the run that filled it)
    this_run: bool


@dataclass
class PlateMap:
    """One destination plate as the run left it: its grid and its used wells."""

    destination: str
    plate: int
    kind: str
    rows: int
    cols: int
    wells: list[PlateWell] = field(default_factory=list)

    def cell(self, w: PlateWell, sources: Mapping[str, set[str]]) -> str:
        """The CSV cell of a used well: `SOURCE:COLONY`, `@RUN` added when the name is shared."""
        text = f"{w.source}:{w.colony_id}"
        text = text + f"@{w.run_id}" if len(sources.get(w.source, ())) > 1 else text
        # a plate named "=..." must not become a spreadsheet formula when the CSV is opened
        return "'" + text if text[:1] in ("=", "+", "-", "@", "\t", "\r") else text


def _grid(kind: str, layout: DestinationConfig | None) -> tuple[int, int]:
    if kind == "plate96":
        return 8, 12
    if layout is not None and layout.slots is None:
        return layout.rows, layout.cols
    return DestinationConfig().rows, DestinationConfig().cols


def _place(well: str, slot: int, kind: str, cols: int) -> tuple[int, int]:
    """(row, col) of a well: from its name on a 96-well plate, from its fill slot on a dish."""
    if kind == "plate96" and well[:1] in ROW_LETTERS and well[1:].isdigit():
        return ROW_LETTERS.index(well[0]), int(well[1:]) - 1
    return slot // cols, slot % cols


def plate_maps(
    journal: Journal, run_id: str, layouts: Mapping[str, DestinationConfig] | None = None
) -> list[PlateMap]:
    """Every destination plate the run used, with all its used wells (other runs' included).

    Args:
        journal: the station journal.
        run_id: the run.
        layouts: the station config's destinations, for a dish's rows x cols (a 96-well plate
            is always 8 x 12; a destination missing here gets the default dish grid).
    """
    layouts = layouts or {}
    source_of: dict[str, str] = {}

    def source(rid: str) -> str:
        if rid not in source_of:
            try:
                source_of[rid] = str(journal.run(rid).request.get("plate") or "plate")
            except Exception:  # a well of a run the journal no longer has
                source_of[rid] = "?"
        return source_of[rid]

    kinds = {p.destination: _kind_of(p.well) for p in journal.picks(run_id) if p.destination}
    out = []
    for dest, plate in journal.run_plates(run_id):
        wells: list[WellRecord] = journal.plate_wells(dest, plate)
        layout = layouts.get(dest)
        kind = layout.kind if layout is not None else kinds.get(dest, _kind_of(wells[0].well))
        rows, cols = _grid(kind, layout)
        pm = PlateMap(dest, plate, kind, rows, cols)
        for w in wells:
            r, c = _place(w.well, w.slot, kind, cols)
            rows = max(rows, r + 1)
            pm.wells.append(
                PlateWell(w.well, r, c, w.run_id, w.colony_id, source(w.run_id), w.run_id == run_id)
            )
        pm.rows = rows
        out.append(pm)
    return out


def _kind_of(well: str | None) -> str:
    return "plate96" if well and well[:1] in ROW_LETTERS[:8] and well[1:].isdigit() else "dish"


def _sources(pm: PlateMap) -> dict[str, set[str]]:
    by: dict[str, set[str]] = {}
    for w in pm.wells:
        by.setdefault(w.source, set()).add(w.run_id)
    return by


def plate_map_csv(maps: Sequence[PlateMap]) -> str:
    """The plate maps as CSV grids, one block per plate (a blank line between two plates).

    Each block: a header `DESTINATION plate N,1,2,...,12`, then one row per plate row (A, B, ...)
    whose cells are `SOURCE:COLONY` for a used well, empty for a free one.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for i, pm in enumerate(maps):
        if i:
            w.writerow([])
        sources = _sources(pm)
        cells = {(x.row, x.col): pm.cell(x, sources) for x in pm.wells}
        w.writerow([f"{pm.destination} plate {pm.plate}", *range(1, pm.cols + 1)])
        for r in range(pm.rows):
            w.writerow([ROW_LETTERS[r], *(cells.get((r, c), "") for c in range(pm.cols))])
    return buf.getvalue()


def colour_of(source: str, order: Sequence[str]) -> tuple[int, int, int]:
    """The BGR colour of a source plate (stable within one picture: by first appearance)."""
    return PALETTE_BGR[list(order).index(source) % len(PALETTE_BGR)]


def hex_colour(bgr: tuple[int, int, int]) -> str:
    """`#rrggbb` of a BGR triple."""
    b, g, r = bgr
    return f"#{r:02x}{g:02x}{b:02x}"


def draw_plate_maps(maps: Sequence[PlateMap], path: Path) -> Path | None:
    """`plate_map.png`: every plate of `maps` stacked, used wells coloured by source plate.

    Returns the path, or None when the run used no well.
    """
    import cv2
    import numpy as np

    if not maps:
        return None
    pitch, margin, title_h = 34, 30, 34
    width = max(margin * 2 + pm.cols * pitch for pm in maps) + 200
    blocks = []
    for pm in maps:
        order = list(dict.fromkeys(w.source for w in pm.wells))
        h = title_h + margin + pm.rows * pitch + 10
        img = np.full((h, width, 3), 255, np.uint8)
        font = cv2.FONT_HERSHEY_SIMPLEX
        cv2.putText(img, f"{pm.destination} (plate {pm.plate})", (8, 22), font, 0.6, (0, 0, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
        x0, y0 = margin + 6, title_h + margin
        for c in range(pm.cols):
            cv2.putText(img, str(c + 1), (x0 + c * pitch - 6, y0 - 14), font, 0.4, (80, 80, 80),
                        1, cv2.LINE_AA)  # fmt: skip
        for r in range(pm.rows):
            cv2.putText(img, ROW_LETTERS[r], (8, y0 + r * pitch + 5), font, 0.45, (80, 80, 80), 1,
                        cv2.LINE_AA)  # fmt: skip
            for c in range(pm.cols):
                cv2.circle(img, (x0 + c * pitch, y0 + r * pitch), 13, (190, 190, 190), 1,
                           cv2.LINE_AA)  # fmt: skip
        for w in pm.wells:
            centre = (x0 + w.col * pitch, y0 + w.row * pitch)
            cv2.circle(img, centre, 12, colour_of(w.source, order), -1, cv2.LINE_AA)
            if w.this_run:
                cv2.circle(img, centre, 15, (0, 0, 0), 2, cv2.LINE_AA)
        lx = x0 + pm.cols * pitch + 10
        for k, src in enumerate(order):
            y = y0 + k * 22
            cv2.circle(img, (lx, y), 8, colour_of(src, order), -1, cv2.LINE_AA)
            cv2.putText(img, src[:24], (lx + 14, y + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        blocks.append(img)
    cv2.imwrite(str(path), np.vstack(blocks))
    return path


def diameter_px(area_px: float | None) -> float | None:
    """The diameter of the circle of the same area [px]."""
    return None if area_px is None else 2.0 * math.sqrt(area_px / math.pi)


_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>colonypick run {{ run.run_id }}</title>
<style>
body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;
text-align:right}th{background:#f3f3f3}td.t{text-align:left}img{max-width:100%}
.bad{color:#b00}.ok{color:#070}.sw{display:inline-block;width:.9em;height:.9em;border-radius:50%;
vertical-align:middle}
</style></head><body>
<h1>colonypick run {{ run.run_id }}</h1>
<ul>
<li>station <code>{{ run.station }}</code>, source plate <b>{{ source }}</b>,
state <b>{{ run.state }}</b>{% if run.message %}: {{ run.message }}{% endif %}</li>
<li>colonies found {{ counts.found }}, pickable {{ counts.pickable }}, planned
{{ counts.planned }}, picked {{ counts.picked }}, failed {{ counts.failed }}, skipped
{{ counts.skipped }}</li>
<li>started {{ started }}{% if wall %}, {{ "%.1f"|format(wall) }} s request to end{% endif %}</li>
<li>files: <a href="report.md">report.md</a>, <a href="picks.csv">picks.csv</a>,
<a href="plate_map.csv">plate_map.csv</a>, <a href="run.json">run.json</a></li>
</ul>
{% if figures %}<h2>Figures</h2><table>{% for k, v in figures.items() %}
<tr><td class="t">{{ k }}</td><td>{{ v }}</td></tr>{% endfor %}</table>{% endif %}
<h2>Plate</h2>
{% if overlay %}<p>Green circle: picked; orange: planned, not picked; red cross: not pickable;
magenta cross: not selected by the run's selection; blue dot: where the tip landed.</p>
<img src="{{ overlay }}" alt="overlay">
{% elif image %}<img src="{{ image }}" alt="captured image">{% else %}<p>No image.</p>{% endif %}
{% if points %}<h3>Planned vs reached, in the arm's frame</h3><img src="{{ points }}" alt="points">
{% endif %}
<h2>Destination</h2>
{% if plate_map %}<img src="{{ plate_map }}" alt="plate map">
<p>{% for src, col in legend %}<span class="sw" style="background:{{ col }}"></span>
{{ src }} {% endfor %}(ringed: this run's wells)</p>{% else %}<p>No well used.</p>{% endif %}
<h2>Picks</h2>
<table><tr><th>#</th><th>colony</th><th>pixel (u, v)</th><th>target x, y, z [mm]</th>
<th>reached x, y, z [mm]</th><th>destination</th><th>well</th><th>outcome</th>
<th>error [mm]</th><th>started</th><th>cycle [s]</th><th>reason</th></tr>
{% for p in picks %}<tr><td>{{ p.n }}</td><td>{{ p.colony }}</td><td>{{ p.pixel }}</td>
<td>{{ p.target }}</td><td>{{ p.reached }}</td><td class="t">{{ p.destination }}</td>
<td>{{ p.well }}</td><td class="t {{ p.cls }}">{{ p.outcome }}</td><td>{{ p.error }}</td>
<td>{{ p.started }}</td><td>{{ p.cycle }}</td><td class="t">{{ p.reason }}</td></tr>
{% endfor %}</table>
<h2>Colonies</h2>
<table><tr><th>colony</th><th>pick pixel (u, v)</th><th>area [px]</th><th>diameter [px]</th>
<th>score</th><th>on the agar x, y [mm]</th><th>diameter [mm]</th><th>area [mm&sup2;]</th>
<th>circularity</th><th>isolation [mm]</th><th>rim [mm]</th><th>colour</th><th>hue [deg]</th>
<th>L*</th><th>meets selection</th><th>selected</th><th>pick</th><th>why not</th></tr>
{% for d in colonies %}<tr><td>{{ d.colony }}</td><td>{{ d.pixel }}</td><td>{{ d.area }}</td>
<td>{{ d.diameter }}</td><td>{{ d.score }}</td><td>{{ d.target }}</td>
<td>{{ d.diameter_mm }}</td><td>{{ d.area_mm2 }}</td><td>{{ d.circularity }}</td>
<td>{{ d.isolation_mm }}</td><td>{{ d.rim_mm }}</td><td class="t">{{ d.colour }}</td>
<td>{{ d.hue }}</td><td>{{ d.lightness }}</td><td class="t">{{ d.meets }}</td>
<td class="t {{ 'ok' if d.selected else 'bad' }}">{{ 'yes' if d.selected else 'no' }}</td>
<td class="t">{{ d.outcome }}</td><td class="t">{{ d.reason }}</td></tr>{% endfor %}</table>
{% if phases %}<h2>Time per phase</h2><table><tr><th>phase</th><th>total [s]</th></tr>
{% for k, v in phases %}<tr><td class="t">{{ k }}</td><td>{{ "%.2f"|format(v) }}</td></tr>
{% endfor %}</table>{% endif %}
</body></html>
"""


FEATURE_COLUMNS = ("diameter_mm", "area_mm2", "circularity", "isolation_mm", "rim_mm", "colour",
                   "hue", "lightness")
"""The selection features of a colony, as the record shows them (docs/architecture.md,
Selection)."""


def feature_cells(features: dict[str, Any] | None) -> dict[str, str]:
    """The colonies table's cells of one colony's journalled features ("" where unknown).

    `meets` is yes / no under the run's selection, "" without one; `isolation_mm` "none" when
    the colony has no neighbour at all.
    """
    f = features or {}
    digits = {"diameter_mm": 2, "area_mm2": 2, "circularity": 2, "isolation_mm": 2, "rim_mm": 1,
              "hue": 0, "lightness": 0}
    cells = {k: _fmt(f.get(k), n) for k, n in digits.items()}
    if f.get("diameter_mm") is not None and f.get("isolation_mm") is None:
        cells["isolation_mm"] = "none"
    cells["colour"] = str(f.get("colour") or "")
    sel = f.get("selected")
    cells["meets"] = "" if sel is None else ("yes" if sel else "no")
    return cells


def _fmt(v: float | None, nd: int = 1, scale: float = 1.0) -> str:
    return "" if v is None else f"{v * scale:.{nd}f}"


def _when(t: float | None) -> str:
    import time

    return "" if t is None else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def write_html(
    journal: Journal,
    run_id: str,
    out: Path,
    *,
    maps: Sequence[PlateMap],
    overlay: Path | None,
    plate_map: Path | None,
    points: Path | None = None,
    errors_m: Mapping[int, float] | None = None,
    figures: Mapping[str, Any] | None = None,
) -> Path:
    """`report.html` in `out`: the run record for a browser (see the module docstring)."""
    import jinja2

    run = journal.run(run_id)
    det = {d.colony_id: d for d in journal.detections(run_id)}
    errors_m = errors_m or {}
    picks = []
    for p in journal.picks(run_id):
        d = det.get(p.colony_id)
        cyc = None if p.started_s is None or p.finished_s is None else p.finished_s - p.started_s
        picks.append(
            {
                "n": p.order_idx + 1,
                "colony": p.colony_id,
                "pixel": "" if d is None else f"{d.pick_u:.0f}, {d.pick_v:.0f}",
                "target": ", ".join(_fmt(v, 1, 1000) for v in p.target or ()),
                "reached": ", ".join(_fmt(v, 1, 1000) for v in p.reached_point or ()),
                "destination": p.destination or "",
                "well": p.well or "",
                "outcome": p.outcome or p.phase,
                "cls": "ok" if p.outcome == "picked" else ("bad" if p.outcome else ""),
                "error": _fmt(errors_m.get(p.colony_id), 3, 1000),
                "started": _when(p.started_s),
                "cycle": _fmt(cyc, 2),
                "reason": p.reason or "",
            }
        )
    planned = {p.colony_id: p for p in journal.picks(run_id)}
    most = run.request.get("max_colonies")
    colonies = []
    for d in det.values():
        plan = planned.get(d.colony_id)
        if plan is not None:
            why = ""
        elif d.pickable:
            why = "pickable, not planned" + (f" (max_colonies {most})" if most else "")
        else:
            why = d.reason or "not pickable"
        colonies.append(
            {
                "colony": d.colony_id,
                "pixel": f"{d.pick_u:.0f}, {d.pick_v:.0f}",
                "area": _fmt(d.area_px, 0),
                "diameter": _fmt(diameter_px(d.area_px), 1),
                "score": _fmt(d.score, 2),
                "target": ", ".join(_fmt(v, 1, 1000) for v in (d.target or ())[:2]),
                "selected": plan is not None,
                "outcome": "" if plan is None else (plan.outcome or plan.phase),
                "reason": why,
                **feature_cells(d.features),
            }
        )
    legend: list[tuple[str, str]] = []
    for pm in maps:
        order = list(dict.fromkeys(w.source for w in pm.wells))
        legend += [(s, hex_colour(colour_of(s, order))) for s in order if s not in dict(legend)]
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    html = env.from_string(_HTML).render(
        run=run,
        source=str(run.request.get("plate") or "plate"),
        counts=journal.counts(run_id),
        started=_when(run.created_s),
        wall=None if run.finished_s is None else run.finished_s - run.created_s,
        figures=dict(figures or {}),
        overlay=overlay.name if overlay else None,
        image=Path(run.image_path).name if run.image_path else None,
        plate_map=plate_map.name if plate_map else None,
        points=points.name if points else None,
        legend=legend,
        picks=picks,
        colonies=colonies,
        phases=list(run.phase_times.items()),
    )
    path = out / "report.html"
    path.write_text(html)
    return path
