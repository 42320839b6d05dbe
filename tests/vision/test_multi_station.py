"""One vision worker for two stations: `vision.serve_all_stations` on one router.

Stations `local` and `b` each run their own camera (the rendered sim, each with its own scene),
ik, arm (the real firmware in simavr) and orchestrator (its own journal and runs folder), all as
`colonypick serve NAME --station S` children of the stack's supervisor; one vision worker of
station `local` serves `colonypick/*/vision/segment`. Both runs go at once and must end DONE with
every pickable colony of each station picked once, inside a colony of that station's own scene
(a segment reply delivered to the wrong station would aim at the other scene's colonies).

Needs the shipped weights and the AVR toolchain; skipped without them.
"""

from __future__ import annotations

import shutil
import threading
from pathlib import Path
from typing import Any

import pytest
import yaml

from colonypick.schemas.common import Empty, ServiceInfo
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import StatusReply
from colonypick.services.common.bus import call
from colonypick.services.orchestrator.journal import Journal
from colonypick.stack.demo import station_config, wait_alive
from colonypick.stack.supervisor import (
    STACK_SERVICES,
    ChildSpec,
    Supervisor,
    colonypick_argv,
    free_port,
)
from tests.conftest import wait_for

REPO = Path(__file__).resolve().parents[2]
IK_MODEL = REPO / "services" / "ik" / "models" / "reference_arm" / "model.pt"
VISION_WEIGHTS = REPO / "services" / "vision" / "weights" / "default.pt"

needs_weights = pytest.mark.skipif(
    not VISION_WEIGHTS.exists(), reason="the shipped U-Net weights are not in this checkout"
)
needs_stack = pytest.mark.skipif(
    not (IK_MODEL.exists() and VISION_WEIGHTS.exists())
    or shutil.which("avr-gcc") is None
    or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="needs the shipped IK model and U-Net weights, gcc-avr, avr-libc and libsimavr-dev",
)

STATIONS = {"local": slice(0, 3), "b": slice(3, 5)}
"""Each station's colonies: a different slice of the default scene's isolated ones."""


def station_scene(tmp: Path, station: str, which: slice) -> Path:
    """A scene of a few isolated colonies of the default scene, no marker ink on the lid."""
    from colonypick.sim.scene import load_scene, save_scene

    scene = load_scene()
    keep = set(scene.isolated(4e-3)[which])
    plate = scene.plate.model_copy(update={"marker": 0})
    small = scene.model_copy(
        update={"plate": plate, "colonies": [c for c in scene.colonies if c.id in keep]}
    )
    path = tmp / f"scene-{station}.yaml"
    save_scene(small, path)
    return path


def _png(width: int, height: int) -> bytes:
    import cv2
    import numpy as np

    img = np.full((height, width, 3), (40, 120, 200), np.uint8)
    cv2.circle(img, (width // 2, height // 2), min(width, height) // 6, (230, 230, 220), -1)
    return bytes(cv2.imencode(".png", img)[1].tobytes())


@needs_weights
def test_each_station_gets_the_reply_to_its_own_image(tmp_path: Path) -> None:
    """Three stations ask the one worker at once; each reply is about the image it sent."""
    from colonypick.schemas.keys import parse_alive
    from colonypick.schemas.vision import SegmentReply, SegmentRequest
    from colonypick.services.common.bus import BusConfig, call_blob, open_session

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "vision.yaml"
    cfg.write_text(yaml.safe_dump({"vision": {"serve_all_stations": True, "threads": 1}}))
    specs = [
        ChildSpec("router", colonypick_argv("router", "--listen", endpoint),
                  ready_tcp=("127.0.0.1", port)),
        ChildSpec("vision", colonypick_argv("serve", "vision", "--connect", endpoint,
                                            "--station", "local", "--config", str(cfg))),
    ]  # fmt: skip
    sizes = {"local": (96, 64), "b": (128, 96), "c": (160, 120)}
    got: dict[str, list[tuple[int, int]]] = {s: [] for s in sizes}
    errors: list[BaseException] = []
    with open(tmp_path / "stack.log", "w") as log, Supervisor(specs, out=log, cwd=tmp_path):
        sessions = {s: open_session(BusConfig(connect=[endpoint], station=s)) for s in sizes}
        try:
            for s, session in sessions.items():  # every station sees the worker alive
                def alive(session: Any = session, s: str = s) -> bool:
                    tokens = session.liveliness().get(Keys(s).alive_all, timeout=1.0)
                    return any(
                        (p := parse_alive(str(r.ok.key_expr))) and p[1] == "vision"
                        for r in tokens if r.ok is not None
                    )  # fmt: skip

                assert wait_for(alive, timeout=90), f"station {s} never saw vision's token"

            def ask(s: str) -> None:
                try:
                    for _ in range(3):
                        rep, _mask = call_blob(sessions[s], Keys(s).vision_segment,
                                               SegmentRequest(dish_mode="off"), SegmentReply,
                                               timeout_s=60.0, blob=_png(*sizes[s]))  # fmt: skip
                        got[s].append((rep.width, rep.height))
                except BaseException as exc:
                    errors.append(exc)

            threads = [threading.Thread(target=ask, args=(s,)) for s in sizes]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            info = call(sessions["c"], Keys("c").info("vision"), Empty(), ServiceInfo, 5.0)
        finally:
            for session in sessions.values():
                session.close()
    assert not errors, errors
    assert got == {s: [size] * 3 for s, size in sizes.items()}
    assert info.service == "vision" and info.extra["n_served"] == 9


@needs_stack
def test_one_vision_worker_serves_two_stations_whose_runs_both_complete(tmp_path: Path) -> None:
    from colonypick.services.arm.simavr import build
    from colonypick.sim.scene import load_scene
    from colonypick.station import Station

    build(with_sim=True)  # once, before two arm services would run make at the same time
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scenes: dict[str, Any] = {}
    cfgs: dict[str, dict[str, Any]] = {}
    specs = [
        ChildSpec("router", colonypick_argv("router", "--listen", endpoint),
                  ready_tcp=("127.0.0.1", port)),
    ]  # fmt: skip
    vision_cfg = tmp_path / "vision.yaml"
    vision_cfg.write_text(yaml.safe_dump({"vision": {"serve_all_stations": True}}))
    specs.append(ChildSpec("vision", colonypick_argv(
        "serve", "vision", "--connect", endpoint, "--station", "local",
        "--config", str(vision_cfg))))  # fmt: skip
    for station, which in STATIONS.items():
        work = tmp_path / station
        work.mkdir()
        scene_path = station_scene(tmp_path, station, which)
        scenes[station] = load_scene(scene_path)
        cfg = station_config(scenes[station], str(scene_path), work, str(work / "runs"))
        cfg["bus"] = {"station": station}
        cfgs[station] = cfg
        cfg_path = work / "station.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        for name in ("camera", "ik", "arm", "orchestrator"):
            argv = ["serve", name, "--connect", endpoint, "--station", station,
                    "--config", str(cfg_path)]  # fmt: skip
            if name in ("camera", "arm"):
                argv.append("--sim")
            specs.append(ChildSpec(f"{name}-{station}", colonypick_argv(*argv)))
    assert scenes["local"].colonies and scenes["b"].colonies
    ids = {s: {c.id for c in scenes[s].colonies} for s in STATIONS}
    assert not ids["local"] & ids["b"]  # each scene its own colonies

    log_path = tmp_path / "stack.log"
    finals: dict[str, StatusReply | BaseException] = {}
    with open(log_path, "w") as log, Supervisor(specs, out=log, cwd=tmp_path) as sup:
        exits: dict[str, list[int]] = {}
        sup.on_exit = lambda name, code: exits.setdefault(name, []).append(code)
        clients = {s: Station(connect=endpoint, station=s, timeout_s=10.0).open()
                   for s in STATIONS}  # fmt: skip
        try:
            for s, client in clients.items():
                # vision's token for every station: each station sees its five services alive
                wait_alive(client.session, s, STACK_SERVICES, 120.0, exits)
            runs = {s: c.start_run(plate=f"plate-{s}").run_id for s, c in clients.items()}

            def wait(s: str) -> None:
                try:
                    finals[s] = clients[s].wait(runs[s], timeout_s=150.0)
                except BaseException as exc:  # reported by the assertion below
                    finals[s] = exc

            threads = [threading.Thread(target=wait, args=(s,)) for s in STATIONS]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            # station b's own keys reach the one worker: its info and its segment count
            info = call(clients["b"].session, Keys("b").info("vision"), Empty(), ServiceInfo,
                        timeout_s=5.0)  # fmt: skip
            services_b = {e["service"] for e in clients["b"].services()}
        finally:
            for c in clients.values():
                c.close()
    text = log_path.read_text()
    for s in STATIONS:
        st = finals[s]
        assert isinstance(st, StatusReply), f"{s}: {st!r}\n{text[-4000:]}"
        assert st.state == "DONE", f"{s}: {st}\n{text[-4000:]}"
    assert info.station == "local" and info.extra["n_served"] >= 2
    assert services_b >= {"camera", "vision", "ik", "arm", "orchestrator"}

    for s in STATIONS:
        orch = cfgs[s]["orchestrator"]
        journal = Journal(orch["journal_path"])
        try:
            picks = journal.picks(runs[s])
            counts = journal.counts(runs[s])
            run = journal.run(runs[s])
        finally:
            journal.close()
        assert run.station == s
        assert counts["planned"] >= len(ids[s]) - 1 >= 1, (s, counts)
        assert picks and all(p.outcome == "picked" for p in picks), (s, picks)
        assert counts["picked"] == counts["planned"], (s, counts)
        # every pick inside a colony of this station's own scene, each colony once
        hit = [scenes[s].colony_at(p.reached_point[0], p.reached_point[1]) for p in picks]
        got = [c.id for c in hit if c is not None]
        assert len(got) == len(picks) and len(set(got)) == len(got), (s, got)
        assert set(got) <= ids[s]
        # the capture and the picks went to this station's runs folder, not the other's
        assert (Path(orch["runs_dir"]) / runs[s]).is_dir()
        other = next(o for o in STATIONS if o != s)
        assert not (Path(cfgs[other]["orchestrator"]["runs_dir"]) / runs[s]).exists()
