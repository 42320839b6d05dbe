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

Truth, not belief (docs/architecture.md, The imperfect rig). Every pick is judged where the needle
REALLY went: the tip at the pick's aspirate stroke from the truth rows the simulated arm writes
(`truth_path`: the true joints from the firmware's pulses through the servo plant, placed by FK of
the TRUE URDF), against the TRUE scene (`rig.true_scene`: the dish moved, the agar higher or
lower). With no truth file (the ideal rig's arm writes none, or an older run) the tip falls back
to FK of the reached joints, as before. Footprints come from the true scene, so `inside_rate`,
`pick_error_mm_*` and `touching_picked` above are truth figures too; a pick that lands inside a
colony touching or merging with another is `mixed`, never `inside`. Added keys:

- `rig`: the drawn errors (`RigErrors.model_dump()`; all zero for `--rig ideal`);
- `tips_from_truth`: picks whose tip came from a truth row (the rest: the FK fallback);
- `mixed_picks`: picked colonies whose tip landed inside a touching / merged colony (must be 0);
- `wrong_colony_picks`: picks that landed inside another isolated colony than the one aimed at;
- `isolated_in_scene`: colonies of the true scene isolated by the orchestrator's rule (their
  nearest neighbour at least vision's `isolation_px` away, at the run's measured mm per pixel);
  `isolated_missed`: how many of them no picked colony's tip landed in (`isolated_missed_ids`);
- `target_error_mm_mean`, `target_error_mm_max`: true tip vs the planned pick point in the agar
  plane (x, y) [mm], after calibration when the demo calibrated;
- `target_error_mm_mean_uncalibrated`: the same figure MEASURED on a first pass of the same plate
  with the nominal models only (its own journal); with `--no-calibrate` (or the ideal rig) the run
  itself is uncalibrated and both figures are the same run's;
- `calibrated`: whether the run used calibration; `calibration`: its residuals (`figures` of
  `colonypick.stack.calibrate.calibrate_station`), None without;
- `retries`, `verified_rate`: None until the second look (issue 20, part 3) exists.

`--scenes K [--seed S]` runs K random scenes (`random_scene` seeds S..S+K-1), each with its own
stack start and fresh journal, and returns `{"scenes": [figures of each], "all": {...}}`: counts
summed, rates and means over every pick of every scene, `wall_s` the whole.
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
    from colonypick.sim.rig import RigErrors
    from colonypick.sim.scoring import TruthScore
    from colonypick.station import Station

logger = logging.getLogger(__name__)


class DemoError(RuntimeError):
    """The demo could not run to the end (a service did not start, the run faulted, timeout)."""


def station_config(
    scene: Any,
    scene_path: str | None,
    workdir: Path,
    runs_dir: str,
    rig_file: Path | None = None,
    truth_path: Path | None = None,
    journal_name: str = "journal.sqlite",
) -> dict[str, Any]:
    """The station YAML for a scene: what the orchestrator must know of the simulated bench.

    The scene's destination becomes the station's one named destination: `plate-1` for a 96-well
    plate, `dish-1` for a dish (the names of the simulated station), with the scene's slots. The
    plate centre and agar height are the scene's, the NOMINAL ones, whatever the rig. With
    `rig_file` the simulated devices are told the rig (`arm: {rig_file, truth_path}`, `camera:
    {rig_file}`; docs/architecture.md, The imperfect rig). The arm approaches straight:
    `approach_from: below` would drag the needle through the agar on a descent.
    """
    kind = "plate96" if scene.destination.kind == "well_plate_96" else "dish"
    dest = "plate-1" if kind == "plate96" else "dish-1"
    orch: dict[str, Any] = {
        "runs_dir": runs_dir,
        "journal_path": str(workdir / journal_name),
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
    if rig_file is not None:  # the rig is the simulated devices': say they are simulated
        cfg.setdefault("camera", {}).update({"backend": "sim", "rig_file": str(rig_file)})
        cfg["arm"] = {"backend": "sim", "rig_file": str(rig_file)}
        if truth_path is not None:
            cfg["arm"]["truth_path"] = str(truth_path)
    return cfg


def merge_config(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`base` with `extra` merged in, nested dicts key by key (extra wins); neither is changed."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_config(out[k], v)
        else:
            out[k] = v
    return out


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


#: The demo's URDF: the reference arm (its true one is `rig.true_urdf` of it).
URDF_NAME = "reference_arm"
#: The tip link scored.
TIP_LINK = "syringe_tip"


def tip_function(rig: RigErrors | None) -> Any:
    """`joints -> true tip (3,) [m]`: FK of the TRUE URDF of the reference arm for `rig`."""
    from colonypick.robots import urdf
    from colonypick.sim.rig import RigErrors, true_kinematics

    kin = true_kinematics(rig or RigErrors(), urdf(URDF_NAME).read_text())
    return lambda joints: kin.point(joints, TIP_LINK)


def isolation_m(journal: Journal, run_id: str) -> float:
    """The orchestrator's isolation rule in metres for a run.

    Vision refuses a colony whose edge is closer than `isolation_px` (the run's, else the
    schema's default) to another's; a pixel's size is the median `mm_per_px` the orchestrator
    measured on the run's detections (0.25 mm without any).
    """
    from colonypick.schemas.vision import SegmentRequest

    req = journal.run(run_id).request or {}
    px = req.get("isolation_px")
    if px is None:
        px = SegmentRequest.model_fields["isolation_px"].default
    sizes = [
        float(d.features["mm_per_px"])
        for d in journal.detections(run_id)
        if d.features and d.features.get("mm_per_px")
    ]
    mm_per_px = statistics.median(sizes) if sizes else 0.25
    return float(px) * mm_per_px / 1000.0


def truth_scores(
    journal: Journal, run_id: str, true_scene: Any, truth_path: Path | None, tip_of: Any
) -> list[TruthScore]:
    """Judge every pick of the run against the TRUE scene, from the truth rows (module doc)."""
    from colonypick.sim.rig import read_truth
    from colonypick.sim.scoring import score_truth, truth_tips

    picks = journal.picks(run_id)
    rows = read_truth(truth_path) if truth_path is not None else []
    tips = truth_tips(picks, rows, tip_of)
    return score_truth(picks, tips, true_scene.footprints(), true_scene.gaps_m())


def truth_figures(
    journal: Journal, run_id: str, true_scene: Any, tscores: list[TruthScore]
) -> dict[str, Any]:
    """The truth keys of a run's figures (module docstring): mixed, isolated, target error."""
    from colonypick.sim.scoring import isolated_missed

    picked = {p.colony_id for p in journal.picks(run_id) if p.outcome == "picked"}
    ts = [t for t in tscores if t.colony_id in picked]
    iso = true_scene.isolated(isolation_m(journal, run_id))
    missed = isolated_missed(ts, iso)
    terr = [t.target_error_m * 1000 for t in ts if t.target_error_m is not None]
    return {
        "tips_from_truth": sum(t.from_truth for t in ts),
        "mixed_picks": sum(t.outcome == "mixed" for t in ts),
        "wrong_colony_picks": sum(t.outcome == "wrong" for t in ts),
        "isolated_in_scene": len(iso),
        "isolated_missed": len(missed),
        "isolated_missed_ids": missed,
        "target_error_mm_mean": round(statistics.fmean(terr), 4) if terr else None,
        "target_error_mm_max": round(max(terr), 4) if terr else None,
        "retries": None,
        "verified_rate": None,
    }


def scored_from_truth(tscores: list[TruthScore]) -> list[ScoredPick]:
    """The report's `ScoredPick`s of truth scores (a `mixed` pick is never inside)."""
    return [ScoredPick(t.colony_id, t.aimed, t.error_m, t.outcome == "inside") for t in tscores]


def error_vectors(journal: Journal, run_id: str, tscores: list[TruthScore]) -> list[Any]:
    """(planned x, y; true tip minus planned dx, dy) [m] per picked colony, for the error plot."""
    tips = {t.colony_id: t for t in tscores}
    out = []
    for p in journal.picks(run_id):
        t = tips.get(p.colony_id)
        if p.outcome != "picked" or p.target is None or t is None or t.target_error_m is None:
            continue
        out.append((p.target[0], p.target[1], t.tip[0] - p.target[0],
                    t.tip[1] - p.target[1]))  # fmt: skip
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


class _Stack:
    """The supervised stack of one station file, up (every service alive) inside `with`."""

    def __init__(
        self, cfg_path: Path, port: int, station: str, workdir: Path, log_children: bool,
        startup_timeout_s: float,
    ) -> None:  # fmt: skip
        self.cfg_path, self.port, self.station = cfg_path, port, station
        self.startup_timeout_s = startup_timeout_s
        specs = stack_specs(port, station=station, config=str(cfg_path), sim=True)
        self.out = sys.stderr if log_children else open(workdir / "services.log", "a")  # noqa: SIM115
        self.sup = Supervisor(specs, out=self.out)
        self.exits: dict[str, list[int]] = {}
        self.sup.on_exit = lambda name, code: self.exits.setdefault(name, []).append(code)
        self.client: Station | None = None

    def __enter__(self) -> Station:
        from colonypick.station import Station

        try:
            self.sup.start()
            self.client = Station(
                connect=f"tcp/127.0.0.1:{self.port}", station=self.station, timeout_s=10.0
            )
            self.client.__enter__()
            wait_alive(
                self.client.session, self.station, STACK_SERVICES, self.startup_timeout_s,
                self.exits,
            )  # fmt: skip
        except BaseException:
            self.__exit__()
            raise
        return self.client

    def __exit__(self, *exc: object) -> None:
        try:
            if self.client is not None:
                self.client.__exit__(None, None, None)
                self.client = None
        finally:
            self.sup.stop()
            if self.out is not sys.stderr:
                self.out.close()


def _pick_plate(
    client: Station, plate: str, select: str | None, left_s: float, progress: bool
) -> str:
    """Start a run of the plate on a stack that is up and wait for it to end DONE: its id."""
    from colonypick.station import CallError

    deadline = time.monotonic() + 60
    while True:
        try:
            run_id = client.start_run(plate=plate, select=select).run_id
            break
        except CallError as exc:
            if time.monotonic() > deadline:
                raise DemoError(f"the orchestrator does not take the run: {exc}") from exc
            time.sleep(1.0)
    st = _wait_run(client, run_id, max(10.0, left_s), progress=progress)
    if st is None or st.state != "DONE":
        raise DemoError(
            f"run {run_id} ended in {st.state if st else 'silence'}: "
            f"{st.reason if st else 'no status'}"
        )
    return run_id


def _calibrator() -> Any:
    """`colonypick.stack.calibrate.calibrate_station`, or a DemoError naming what is missing."""
    try:
        from colonypick.stack.calibrate import calibrate_station  # type: ignore[import-not-found,unused-ignore]
    except ImportError as exc:
        raise DemoError(
            "--calibrate needs colonypick.stack.calibrate.calibrate_station, which this install "
            f"lacks ({exc}); run with --no-calibrate"
        ) from exc
    return calibrate_station


def _write_yaml(path: Path, cfg: dict[str, Any]) -> None:
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))


def run_demo(
    scene_path: str | None = None,
    runs_dir: str = "runs",
    port: int | None = None,
    timeout_s: float = 900.0,
    log_children: bool = True,
    station: str = "local",
    startup_timeout_s: float = 240.0,
    select: str | None = None,
    rig: RigErrors | None = None,
    calibrate: bool | None = None,
) -> dict[str, Any]:
    """Run the demo end to end and return its figures (see the module docstring).

    `rig`: the rig's errors (None: the ideal rig, exactly as before issue 20); it is saved as
    `rig.yaml` in the demo's work folder and named in the station file when it is not ideal.
    `calibrate` (None: on for a rig with errors, off for the ideal one): a first pass of the plate
    with the nominal models (its own journal: the measured uncalibrated figures), then
    `calibrate_station` on that stack, its result merged into the station file, the stack
    restarted, and the run that is reported.

    Raises:
        DemoError: a service did not come up, the run ended in FAULT, `timeout_s` passed, or
            calibration was asked for and is not there.
    """
    from colonypick.services.orchestrator.report import draw_error_field
    from colonypick.sim.rig import RigErrors, save_rig, true_scene
    from colonypick.sim.scene import load_scene

    t0 = time.monotonic()
    rig = rig or RigErrors()
    calibrate = (not rig.ideal) if calibrate is None else calibrate
    calibrate_station = _calibrator() if calibrate else None
    runs_dir = str(Path(runs_dir).resolve())  # absolute: it goes into the services' config
    scene = load_scene(scene_path)
    world: Any = true_scene(scene, rig)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    workdir = Path(runs_dir) / ".demo" / stamp
    n = 1
    while workdir.exists():  # --scenes starts several demos within one second
        n += 1
        workdir = Path(runs_dir) / ".demo" / f"{stamp}-{n}"
    workdir.mkdir(parents=True)
    rig_file = workdir / "rig.yaml"
    save_rig(rig, rig_file)
    named = None if rig.ideal else rig_file
    tip_of = tip_function(rig)
    progress = log_children is False

    def config(tag: str) -> tuple[Path, dict[str, Any], Path | None]:
        truth = None if named is None else workdir / f"truth{tag}.jsonl"
        cfg = station_config(scene, scene_path, workdir, runs_dir, named, truth,
                             journal_name=f"journal{tag}.sqlite")  # fmt: skip
        cfg["bus"] = {"station": station}
        return workdir / f"station{tag}.yaml", cfg, truth

    def left() -> float:
        return timeout_s - (time.monotonic() - t0)

    uncal: dict[str, Any] | None = None
    cal_figs: dict[str, Any] | None = None
    uncal_vectors: list[Any] = []
    cfg_path, cfg, truth_path = config("-uncalibrated" if calibrate else "")
    _write_yaml(cfg_path, cfg)
    port = port or free_port()
    with _Stack(cfg_path, port, station, workdir, log_children, startup_timeout_s) as client:
        logger.info("stack up after %.1f s", time.monotonic() - t0)
        run_id = _pick_plate(client, scene.name, select, left(), progress)
        if calibrate_station is not None:
            logger.info("uncalibrated pass %s done; calibrating", run_id)
            try:
                result = dict(calibrate_station(cfg_path, port, station, workdir, rig))
            except (OSError, RuntimeError, ValueError) as exc:
                raise DemoError(f"calibration in the loop failed: {exc}") from exc
            cal_figs = result.pop("figures", None)
    if calibrate_station is not None:
        with Journal(cfg["orchestrator"]["journal_path"]) as j:
            ts = truth_scores(j, run_id, world, truth_path, tip_of)
            uncal = {"run_id": run_id, **truth_figures(j, run_id, world, ts)}
            uncal_vectors = error_vectors(j, run_id, ts)
            uncal["inside_rate"] = figures_of(
                j, run_id, world, scored_from_truth(ts), 0.0, ""
            )["inside_rate"]
        cfg_path, cfg, truth_path = config("")
        cfg = merge_config(cfg, result)
        _write_yaml(cfg_path, cfg)
        port2 = free_port()
        with _Stack(cfg_path, port2, station, workdir, log_children, startup_timeout_s) as client:
            run_id = _pick_plate(client, scene.name, select, left(), progress)
    journal = Journal(cfg["orchestrator"]["journal_path"])
    try:
        ts = truth_scores(journal, run_id, world, truth_path, tip_of)
        scores = scored_from_truth(ts)
        outlines = [Outline(c.id, world.outline_base(c, 90)) for c in world.colonies]
        report = Path(runs_dir) / run_id / "report.md"
        figs = figures_of(journal, run_id, world, scores, time.monotonic() - t0, str(report))
        tf = truth_figures(journal, run_id, world, ts)
        figs["touching_picked"] = tf["mixed_picks"]
        figs.update(tf)
        figs["target_error_mm_mean_uncalibrated"] = (
            uncal["target_error_mm_mean"] if uncal is not None else tf["target_error_mm_mean"]
        )
        figs["calibrated"] = calibrate_station is not None
        figs["calibration"] = cal_figs
        figs["uncalibrated"] = uncal
        figs["rig"] = rig.model_dump(mode="json")
        if select is not None:
            figs.update(selection_figures(journal, run_id, world, select))
        hit = {s.scene_colony for s in scores if s.inside}
        vectors = error_vectors(journal, run_id, ts)
        panels = [("calibrated" if calibrate_station else "this run", vectors)]
        if calibrate_station is not None:
            panels.insert(0, ("uncalibrated (nominal models)", uncal_vectors))
        field = draw_error_field(
            panels, outlines, (*world.plate.center_m, world.plate.dish_radius_m),
            Path(runs_dir) / run_id / "error_field.png",
        )  # fmt: skip
        figs["error_field"] = str(field)
        extra = {
            "scene colonies hit inside (ground truth)": f"{len(hit)} of {len(scene.colonies)}",
            "scene colonies never hit": ", ".join(
                str(c.id) for c in scene.colonies if c.id not in hit
            )
            or "none",
        }
        shown = {k: v for k, v in figs.items() if k not in ("rig", "calibration", "uncalibrated")}
        layouts = load_config(OrchestratorConfig, cfg_path, "orchestrator").destinations
        md = write_report(journal, run_id, runs_dir, scores, outlines, {**shown, **extra}, layouts)
        md.write_text(
            md.read_text() + "\n## Error field: where the tip really went against the plan\n\n"
            f"![error field]({field.name})\n"
        )
    finally:
        journal.close()
    figs["wall_s"] = round(time.monotonic() - t0, 2)
    return figs


#: Figures summed over scenes by `run_scenes`; the rest of `all` are means over every pick.
SUMMED = (
    "colonies_in_scene", "pickable", "picked", "failed", "touching_in_scene", "touching_picked",
    "mixed_picks", "wrong_colony_picks", "isolated_in_scene", "isolated_missed", "tips_from_truth",
)  # fmt: skip
#: Figures averaged over scenes weighted by their picked colonies.
PER_PICK = ("inside_rate", "pick_error_mm_mean", "target_error_mm_mean",
            "target_error_mm_mean_uncalibrated")  # fmt: skip


def all_figures(per_scene: list[dict[str, Any]]) -> dict[str, Any]:
    """The `all` figures of several scenes: counts summed, per-pick figures weighted by picks.

    Maxima are the maxima; a figure None in every scene stays None.
    """
    out: dict[str, Any] = {"scenes": len(per_scene)}
    for k in SUMMED:
        out[k] = sum(int(f.get(k) or 0) for f in per_scene)
    for k in PER_PICK:
        pairs = [(f[k], f["picked"]) for f in per_scene if f.get(k) is not None and f["picked"]]
        w = sum(n for _, n in pairs)
        out[k] = round(sum(v * n for v, n in pairs) / w, 4) if w else None
    for k in ("pick_error_mm_max", "target_error_mm_max"):
        vals = [f[k] for f in per_scene if f.get(k) is not None]
        out[k] = max(vals) if vals else None
    out["all_pickable_picked"] = all(f["picked"] == f["pickable"] for f in per_scene)
    return out


def run_scenes(
    k: int, seed: int = 0, runs_dir: str = "runs", **kwargs: Any
) -> dict[str, Any]:
    """`colonypick demo --scenes K`: K random scenes (seeds `seed`.. `seed+K-1`), one demo each.

    Each scene is written to the demo folder and run with its own stack start and fresh journal
    (a destination never runs out of wells); `kwargs` go to `run_demo`. Returns `{"scenes":
    [...], "all": {...}}` (each scene's figures carry its `scene_seed`).
    """
    from colonypick.sim.scene import random_scene, save_scene

    if k < 1:
        raise ValueError(f"--scenes must be at least 1, not {k}")
    t0 = time.monotonic()
    folder = Path(runs_dir).resolve() / ".demo" / "scenes"
    folder.mkdir(parents=True, exist_ok=True)
    scenes = []
    for s in range(seed, seed + k):
        path = folder / f"random-{s}.yaml"
        save_scene(random_scene(s), path)
        figs = run_demo(scene_path=str(path), runs_dir=runs_dir, **kwargs)
        scenes.append({"scene_seed": s, **figs})
        logger.info("scene %d of %d (seed %d) done", len(scenes), k, s)
    return {"scenes": scenes, "all": {**all_figures(scenes),
                                      "wall_s": round(time.monotonic() - t0, 2)}}
