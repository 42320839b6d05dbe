"""`colonypick demo`: the whole stack in simulation, one plate picked, scored and reported.

Steps: write a station config for the scene (plate centre, agar height, destination slots, a fresh
journal), start the router and every service under the supervisor with `--sim` (the firmware in
simavr, the rendered camera), start a run, wait for "nothing found: all samples collected", score
every pick against the scene (distance from FK of the reached joints to the colony outline, 0
inside: `colonypick.sim.scoring`), write the report, stop everything.

Figures (the JSON keys of `colonypick demo --json`):

- `colonies_in_scene`: colonies in the scene file;
- `pickable`: colonies vision found pickable and the run planned; `picked`, `failed`: outcomes;
- `inside_rate`: share of picked colonies whose tip landed inside the colony;
- `touching_in_scene`: scene colonies that touch or merge with another (their outlines meet);
  a picker must refuse them: `touching_picked`, the picks that landed inside one, should be 0;
- `pick_error_mm_mean`, `pick_error_mm_max`: distance from the tip to the colony, 0 inside [mm];
- `compute_ms_per_pick_median`: capture to command with motion excluded: the capture, segment and
  plan time shared over the picks plus the pick's own IK time [ms];
- `cycle_s_per_colony_median`: start to end of one pick (approach, sample, retract, dispense) [s];
- `wall_s`: the whole demo, start-up and shut-down included [s]; `report`: path of report.md.

With `--select EXPR` (docs/architecture.md, Selection), also:

- `select`: the expression; `selected`: scene colonies that meet it by the scene's truth (their
  `colour`, their size, gaps and rim from the outlines);
- `picked_not_selected`: picks that landed in a scene colony that does not meet it (must be 0).
"""

from __future__ import annotations

import logging
import statistics
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from colonypick.services.common.config import load_config
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.report import Outline, ScoredPick, cycle_s, write_report
from colonypick.stack.supervisor import STACK_SERVICES, Supervisor, free_port, stack_specs

if TYPE_CHECKING:
    from colonypick.schemas.orchestrator import StatusReply
    from colonypick.station import Station

logger = logging.getLogger(__name__)


class DemoError(RuntimeError):
    """The demo could not run to the end (a service did not start, the run faulted, timeout)."""


def station_config(
    scene: Any, scene_path: str | None, workdir: Path, runs_dir: str
) -> dict[str, Any]:
    """The station YAML for a scene: what the orchestrator must know of the simulated bench.

    The scene's destination becomes the station's one named destination: `plate-1` for a 96-well
    plate, `dish-1` for a dish (the names of the simulated station), with the scene's slots.
    """
    kind = "plate96" if scene.destination.kind == "well_plate_96" else "dish"
    dest = "plate-1" if kind == "plate96" else "dish-1"
    orch: dict[str, Any] = {
        "runs_dir": runs_dir,
        "journal_path": str(workdir / "journal.sqlite"),
        "plate_center_m": list(scene.plate.center_m),
        "agar_z_m": scene.plate.agar_z_m,
        "destinations": {
            dest: {"kind": kind, "slots": [list(s) for s in scene.destination.slots()]}
        },
        "default_destination": dest,
    }
    cfg: dict[str, Any] = {"orchestrator": orch}
    if scene_path is not None:
        cfg["camera"] = {"scene": str(scene_path)}
    return cfg


def wait_alive(
    session: Any,
    station: str,
    names: tuple[str, ...],
    timeout_s: float,
    exits: dict[str, list[int]] | None = None,
) -> None:
    """Block until every service in `names` has its liveliness token.

    Raises DemoError on timeout, or as soon as a service has exited twice without coming up
    (`exits`: the exit codes per service, filled by the supervisor).
    """
    from colonypick.schemas.keys import Keys, parse_alive

    keys = Keys(station)
    deadline = time.monotonic() + timeout_s
    seen: set[str] = set()
    while time.monotonic() < deadline:
        for name, codes in (exits or {}).items():
            if name not in seen and len(codes) >= 2:
                raise DemoError(
                    f"{name} exited {len(codes)} times (codes {codes}) before it came up; "
                    "its log lines above say why"
                )
        seen = set()
        for reply in session.liveliness().get(keys.alive_all, timeout=1.0):
            if reply.ok is not None:
                parsed = parse_alive(str(reply.ok.key_expr))
                if parsed:
                    seen.add(parsed[1])
        if set(names) <= seen:
            return
        time.sleep(0.5)
    raise DemoError(f"services not up after {timeout_s:.0f} s: {sorted(set(names) - seen)}")


def score_run(journal: Journal, run_id: str, scene: Any) -> list[ScoredPick]:
    """Score every pick that reached its sample against the scene colony it aimed at."""
    from colonypick.sim.scoring import match_colony, score_pick

    footprints = scene.footprints()
    out: list[ScoredPick] = []
    for p in journal.picks(run_id):
        if p.reached_point is None or p.target is None:
            continue
        fp = match_colony(p.target, footprints)
        if fp is None:
            continue
        s = score_pick(p.reached_point, fp)
        out.append(ScoredPick(p.colony_id, fp.colony_id, s.error_m, s.inside))
    return out


def truth_features(scene: Any) -> dict[int, dict[str, Any]]:
    """The selection features of each scene colony by the scene's truth (id -> features).

    Size from the outline (equivalent diameter, area, 4*pi*area/perimeter^2), `isolation_mm`
    from the outlines' gaps (None alone), `rim_mm` from the dish's inner radius, the colour class
    and hue / lightness of the colony's body colour, a score of 1.
    """
    import math

    import cv2
    import numpy as np

    gaps = scene.gaps_m()
    cx, cy = scene.plate.center_m
    out: dict[int, dict[str, Any]] = {}
    for c in scene.colonies:
        poly = scene.outline_base(c, 180)
        x, y = poly[:, 0], poly[:, 1]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))
        per = float(np.linalg.norm(poly - np.roll(poly, 1, axis=0), axis=1).sum())
        d = 2 * math.sqrt(area / math.pi)
        rgb = np.asarray(c.color, np.float32).reshape(1, 1, 3)
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).reshape(3)
        hue = float(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).reshape(3)[0])
        gap = gaps.get(c.id, math.inf)
        rim = scene.plate.dish_radius_m - math.hypot(c.x_m - cx, c.y_m - cy) - d / 2
        out[c.id] = {
            "diameter_mm": d * 1000, "area_mm2": area * 1e6,
            "circularity": min(1.0, 4 * math.pi * area / per**2),
            "isolation_mm": None if math.isinf(gap) else max(0.0, gap) * 1000,
            "rim_mm": max(0.0, rim) * 1000, "score": 1.0, "hue": hue,
            "lightness": float(lab[0]), "colour": c.colour_name(),
        }  # fmt: skip
    return out


def selection_figures(
    journal: Journal, run_id: str, scene: Any, select: str
) -> dict[str, Any]:
    """`select`, `selected` and `picked_not_selected` of a run with a selection (see above).

    A pick is matched to the scene colony its planned target lies in (or nearest to).
    """
    from colonypick.services.common.select import parse_selection
    from colonypick.sim.scoring import match_colony

    sel = parse_selection(select)
    truth = truth_features(scene)
    meets = {i for i, f in truth.items() if sel.holds(f)}
    footprints = scene.footprints()
    wrong = 0
    for p in journal.picks(run_id):
        if p.outcome != "picked" or p.target is None:
            continue
        fp = match_colony(p.target, footprints)
        if fp is None or fp.colony_id not in meets:
            wrong += 1
    return {"select": select, "selected": len(meets), "picked_not_selected": wrong}


def figures_of(
    journal: Journal, run_id: str, scene: Any, scores: list[ScoredPick], wall_s: float, report: str
) -> dict[str, Any]:
    """The demo's figures (see the module docstring)."""
    counts = journal.counts(run_id)
    run = journal.run(run_id)
    picks = journal.picks(run_id)
    picked = [p for p in picks if p.outcome == "picked"]
    picked_ids = {p.colony_id for p in picked}
    sc = [s for s in scores if s.colony_id in picked_ids]
    errs = [s.error_m * 1000 for s in sc]
    touching = {i for i, gap in scene.gaps_m().items() if gap <= 0}
    shared = sum(run.phase_times.get(k, 0.0) for k in ("capture", "segment", "plan"))
    n = max(1, len(picks))
    compute = [shared / n + (p.compute_s or 0.0) for p in picked]
    cycles = [c for c in (cycle_s(p) for p in picked) if c is not None]

    def r(v: float | None, nd: int) -> float | None:
        return None if v is None else round(v, nd)

    return {
        "colonies_in_scene": len(scene.colonies),
        "pickable": counts["planned"],
        "picked": counts["picked"],
        "failed": counts["failed"],
        "inside_rate": r(sum(s.inside for s in sc) / len(sc), 4) if sc else None,
        "touching_in_scene": len(touching),
        "touching_picked": sum(1 for s in sc if s.inside and s.scene_colony in touching),
        "pick_error_mm_mean": r(statistics.fmean(errs), 4) if errs else None,
        "pick_error_mm_max": r(max(errs), 4) if errs else None,
        "compute_ms_per_pick_median": r(statistics.median(compute) * 1000, 2) if compute else None,
        "cycle_s_per_colony_median": r(statistics.median(cycles), 3) if cycles else None,
        "wall_s": round(wall_s, 2),
        "report": report,
    }


def _wait_run(client: Station, run_id: str, timeout_s: float, progress: bool) -> StatusReply | None:
    """The run's final status, or its last one (None if none came) when `timeout_s` passes.

    Raises:
        DemoError: the orchestrator stopped answering (it died and was not restarted in time).
    """
    from colonypick.stack.progress import RunProgress
    from colonypick.station import NoReply, RunTimeout

    try:
        if not progress:
            return client.wait(run_id, timeout_s=timeout_s)
        with RunProgress() as bar:
            return client.wait(run_id, timeout_s=timeout_s, on_status=bar)
    except RunTimeout as exc:
        return exc.last
    except NoReply as exc:
        raise DemoError(str(exc)) from exc


def run_demo(
    scene_path: str | None = None,
    runs_dir: str = "runs",
    port: int | None = None,
    timeout_s: float = 900.0,
    log_children: bool = True,
    station: str = "local",
    startup_timeout_s: float = 240.0,
    select: str | None = None,
) -> dict[str, Any]:
    """Run the demo end to end and return its figures (see the module docstring).

    Raises:
        DemoError: a service did not come up, the run ended in FAULT, or `timeout_s` passed.
    """
    from colonypick.sim.scene import load_scene
    from colonypick.station import CallError, Station

    t0 = time.monotonic()
    runs_dir = str(Path(runs_dir).resolve())  # absolute: it goes into the services' config
    scene = load_scene(scene_path)
    port = port or free_port()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    workdir = Path(runs_dir) / ".demo" / stamp
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = workdir / "station.yaml"
    cfg = station_config(scene, scene_path, workdir, runs_dir)
    cfg["bus"] = {"station": station}
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    specs = stack_specs(port, station=station, config=str(cfg_path), sim=True)
    out = sys.stderr if log_children else open(workdir / "services.log", "w")  # noqa: SIM115
    sup = Supervisor(specs, out=out)
    exits: dict[str, list[int]] = {}
    sup.on_exit = lambda name, code: exits.setdefault(name, []).append(code)
    run_id: str | None = None
    try:
        sup.start()
        with Station(connect=f"tcp/127.0.0.1:{port}", station=station, timeout_s=10.0) as client:
            wait_alive(client.session, station, STACK_SERVICES, startup_timeout_s, exits)
            logger.info("stack up after %.1f s", time.monotonic() - t0)
            deadline = time.monotonic() + 60
            while True:
                try:
                    run_id = client.start_run(plate=scene.name, select=select).run_id
                    break
                except CallError as exc:
                    if time.monotonic() > deadline:
                        raise DemoError(f"the orchestrator does not take the run: {exc}") from exc
                    time.sleep(1.0)
            left = max(10.0, timeout_s - (time.monotonic() - t0))
            st = _wait_run(client, run_id, left, progress=log_children is False)
        if st is None or st.state != "DONE":
            raise DemoError(
                f"run {run_id} ended in {st.state if st else 'silence'}: "
                f"{st.reason if st else 'no status'}"
            )
    finally:
        sup.stop()
        if out is not sys.stderr:
            out.close()
    journal = Journal(cfg["orchestrator"]["journal_path"])
    try:
        scores = score_run(journal, run_id, scene)
        outlines = [Outline(c.id, scene.outline_base(c, 90)) for c in scene.colonies]
        report = Path(runs_dir) / run_id / "report.md"
        figs = figures_of(journal, run_id, scene, scores, time.monotonic() - t0, str(report))
        if select is not None:
            figs.update(selection_figures(journal, run_id, scene, select))
        hit = {s.scene_colony for s in scores if s.inside}
        extra = {
            "scene colonies hit inside (ground truth)": f"{len(hit)} of {len(scene.colonies)}",
            "scene colonies never hit": ", ".join(
                str(c.id) for c in scene.colonies if c.id not in hit
            )
            or "none",
        }
        layouts = load_config(OrchestratorConfig, cfg_path, "orchestrator").destinations
        write_report(journal, run_id, runs_dir, scores, outlines, {**figs, **extra}, layouts)
    finally:
        journal.close()
    figs["wall_s"] = round(time.monotonic() - t0, 2)
    return figs
