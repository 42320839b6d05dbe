"""IK benchmark: the MDN + checked refinement vs pytorch-kinematics' numerical IK, same targets.

For each arm (the reference arm with its shipped model, the gantry, SO-101, KUKA iiwa, and random
arms generated here that nobody tuned for), an MDN is trained with the default recipe (position +
tool pitch; ``--recipe paper``: the paper's) unless a model folder exists for it, then both
solvers get the same reachable targets (FK of uniform joints) and the same targets outside the
workspace.

Baseline: ``pytorch_kinematics.PseudoInverseIK``, position only (orientation weight 0), joint
limits enforced, 0.1 mm position tolerance, early stop when any restart converges, run at each
budget of ``--pk-budgets`` (random restarts x iterations per restart):

- ``10x50``: 10 restarts at the library's default 50 iterations (the figure quoted before);
- ``44x50``: as many starts as ours (20 network modes + 24 fallback starts) at the library's
  iterations;
- ``40x200``: 40 restarts of 200 iterations, more iterations than our solver spends at most
  (20 modes x 40 iterations, then 24 fallback starts x 100 for the targets that missed).

    .venv/bin/python bench/ik.py                # everything, default recipe (~15 min on 2 cores)
    .venv/bin/python bench/ik.py --arms reference --n 300 --json
    .venv/bin/python bench/ik.py --arms reference --n 50 --n-latency 5   # a quick look

``raw_mdn_best_of_4_checked_mm_median`` is the network before any refinement, without an
approach constraint: asked at 4 tool pitches, the answer whose FK lands closest is kept (one FK
per pitch). ``raw_mdn_one_answer_mm_median`` is one answer, unchecked: the heaviest mode at the
pitch of the configuration that generated the target (``colonypick ik eval`` reports it as
``raw_true_pitch_error_mm_median``, and the one answer at pitch 0, syringe down, as
``down_raw_error_mm_median``).

Prints a table and, with ``--json``, one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from colonypick.services.ik.config import DEFAULT_MODEL  # noqa: E402
from colonypick.services.ik.evaluate import outside_targets  # noqa: E402
from colonypick.services.ik.kinematics import Kinematics  # noqa: E402
from colonypick.services.ik.random_arm import random_arm_urdf  # noqa: E402
from colonypick.services.ik.solver import IKSolver  # noqa: E402
from colonypick.services.ik.train import RECIPES, Recipe, train_mdn  # noqa: E402

ARMS: dict[str, tuple[str, str]] = {
    "reference": ("robots/reference_arm.urdf", "syringe_tip"),
    "gantry": ("robots/gantry.urdf", "syringe_tip"),
    "so101": ("robots/so101.urdf", "gripperframe"),
    "iiwa": ("robots/kuka_iiwa.urdf", "lbr_iiwa_link_7"),
    "random4p": ("random:4:101:p", "tip"),
    "random6": ("random:6:202", "tip"),
}


def load_kin(spec: str, tip: str) -> Kinematics:
    if spec.startswith("random:"):
        parts = spec.split(":")
        text = random_arm_urdf(int(parts[1]), int(parts[2]), prismatic=len(parts) > 3)
        return Kinematics(text, tip)
    return Kinematics.from_file(ROOT / spec, tip)


def get_solver(name: str, kin: Kinematics, work: Path, recipe: Recipe) -> tuple[IKSolver, float]:
    if name == "reference" and (DEFAULT_MODEL / "model.pt").exists():
        solver = IKSolver.load(DEFAULT_MODEL)
        return solver, float(solver.metrics.get("train_wall_s", float("nan")))
    d = work / name
    if not (d / "model.pt").exists():
        train_mdn(kin, d, recipe, progress=False, plots=False, n_eval=200)
    solver = IKSolver.load(d)
    return solver, float(solver.metrics.get("train_wall_s", float("nan")))


def bench_ours(
    solver: IKSolver, q: np.ndarray, x: np.ndarray, out: np.ndarray, n_lat: int
) -> dict[str, Any]:
    """Our checked solver on targets ``x`` (FK of joints ``q``) and outside targets ``out``."""
    t = time.perf_counter()
    res = solver.solve(x)
    batch_s = time.perf_counter() - t
    lat = []
    for i in range(min(n_lat, len(x))):
        t = time.perf_counter()
        solver.solve(x[i : i + 1])
        lat.append(time.perf_counter() - t)
    res_out = solver.solve(out)
    one = float("nan")
    if solver.net is not None and solver.conditioned:
        # One network answer, given the pitch instead of searching four of them.
        raw_q = solver.net.predict(x, solver.kin.tool_pitch(q, solver.pitch_axis))
        one = float(np.median(np.linalg.norm(solver.kin.fk(raw_q) - x, axis=1)) * 1e3)
    return {
        "success_0_1mm": float(np.mean(res.ok & (res.error_m <= 1e-4))),
        "success_1mm": float(np.mean(res.error_m <= 1e-3)),
        "raw_mdn_best_of_4_checked_mm_median": float(np.median(res.raw_error_m) * 1e3),
        "raw_mdn_one_answer_mm_median": one,
        "error_mm_median": float(np.median(res.error_m) * 1e3),
        "latency_ms_median": float(np.median(lat) * 1e3),
        "throughput_per_s": float(len(x) / batch_s),
        "unreachable_rejected": float(np.mean(~res_out.ok)),
    }


def bench_pk(
    kin: Kinematics, x: np.ndarray, out: np.ndarray, n_lat: int, restarts: int = 10,
    iterations: int = 50,
) -> dict[str, Any]:
    """pytorch-kinematics' numerical IK with ``restarts`` random starts of ``iterations`` each."""
    import pytorch_kinematics as pk

    chain = kin.pk_serial_chain(dtype=torch.float64)
    limits = torch.tensor(np.stack([kin.lower, kin.upper], axis=1), dtype=torch.float64)

    def make() -> Any:
        return pk.PseudoInverseIK(
            chain, pos_tolerance=1e-4, rot_tolerance=1e9, num_retries=restarts,
            joint_limits=limits, max_iterations=iterations, orientation_weight=0.0,
            early_stopping_any_converged=True, clamp_to_limits=True,
        )

    def run(targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ik = make()
        m = torch.eye(4, dtype=torch.float64).repeat(len(targets), 1, 1)
        m[:, :3, 3] = torch.as_tensor(targets)
        sol = ik.solve(pk.Transform3d(matrix=m, dtype=torch.float64))
        best = sol.err_pos.argmin(dim=1)
        q = sol.solutions[torch.arange(len(targets)), best].detach().numpy()
        within = kin.within_limits(q, atol=1e-9)
        err = np.linalg.norm(kin.fk(q) - targets, axis=1)
        return err, within

    t = time.perf_counter()
    err, within = run(x)
    batch_s = time.perf_counter() - t
    lat = []
    for i in range(min(n_lat, len(x))):
        t = time.perf_counter()
        run(x[i : i + 1])
        lat.append(time.perf_counter() - t)
    err_out, _ = run(out)
    return {
        "restarts": restarts,
        "iterations": iterations,
        "success_0_1mm": float(np.mean((err <= 1e-4) & within)),
        "success_1mm": float(np.mean((err <= 1e-3) & within)),
        "error_mm_median": float(np.median(err) * 1e3),
        "latency_ms_median": float(np.median(lat) * 1e3),
        "throughput_per_s": float(len(x) / batch_s),
        "unreachable_rejected": float(np.mean(err_out > 1e-4)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", default=",".join(ARMS), help="comma-separated: " + ",".join(ARMS))
    ap.add_argument("--n", type=int, default=1000, help="reachable targets per arm")
    ap.add_argument("--n-outside", type=int, default=300, help="outside targets per arm")
    ap.add_argument("--n-latency", type=int, default=100, help="single-target solves timed")
    ap.add_argument("--epochs", type=int, default=None, help="override the recipe's epochs")
    ap.add_argument("--recipe", choices=sorted(RECIPES), default="default")
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_ik"), help="model cache")
    ap.add_argument(
        "--pk-budgets", default="10x50,44x50,40x200",
        help="baseline budgets, RESTARTSxITERATIONS, comma-separated",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    budgets = [tuple(int(v) for v in b.split("x")) for b in args.pk_budgets.split(",")]
    torch.set_num_threads(1)
    recipe = RECIPES[args.recipe]()
    if args.epochs is not None:
        recipe = replace(recipe, epochs=args.epochs)
    work = Path(args.work) / args.recipe
    results: dict[str, Any] = {}
    for name in args.arms.split(","):
        spec, tip = ARMS[name]
        kin = load_kin(spec, tip)
        solver, train_s = get_solver(name, kin, work, recipe)
        rng = np.random.default_rng(2024)
        q = kin.sample(args.n, rng)
        x = kin.fk(q)
        out = outside_targets(solver, args.n_outside, rng)
        ours = bench_ours(solver, q, x, out, args.n_latency)
        base = {
            f"pk_numerical_{r}x{i}": bench_pk(kin, x, out, min(args.n_latency, 50), r, i)
            for r, i in budgets
        }
        results[name] = {
            "robot": kin.robot_name, "joints": kin.n, "train_wall_s": train_s, "mdn": ours,
            **base,
        }
        print(f"\n{name}: {kin.robot_name}, {kin.n} joints, MDN training {train_s:.1f} s")
        head = "".join(f"{'pk ' + k.removeprefix('pk_numerical_'):>12s}" for k in base)
        print(f"  {'':28s} {'MDN+DLS (ours)':>16s}{head}")
        for key in ("success_0_1mm", "success_1mm", "error_mm_median", "latency_ms_median",
                    "throughput_per_s", "unreachable_rejected"):
            row = "".join(f"{b[key]:12.5g}" for b in base.values())
            print(f"  {key:28s} {ours[key]:16.5g}{row}")
        for key in ("raw_mdn_best_of_4_checked_mm_median", "raw_mdn_one_answer_mm_median"):
            print(f"  {key:36s} {ours[key]:8.5g}")
        sys.stdout.flush()
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
