"""Evaluate a solver on fresh targets: accuracy, rejection of unreachable points, speed, smoothness.

Reachable targets are FK of joints drawn uniformly within the limits (a different seed from the
training data); unreachable ones lie on a shell well outside the reach of the arm. The joint
error compares the answer with the configuration that generated the target: for a redundant arm
(or one with elbow-up/elbow-down pairs) several configurations reach the same point, so a large
joint error with a tiny position error is a different valid answer, not a mistake.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from colonypick.services.ik.solver import IKSolver, SolveOptions

log = logging.getLogger(__name__)


def outside_targets(solver: IKSolver, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points certainly outside the workspace, shape (n, 3) [m].

    They lie 1.3-2x the largest distance any sampled configuration puts the tip from the first
    joint's position, in random directions around it.
    """
    kin = solver.kin
    q = kin.sample(20_000, rng)
    pos = kin.fk(q)
    centre = kin.first_joint_position
    reach = float(np.max(np.linalg.norm(pos - centre, axis=1)))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = reach * rng.uniform(1.3, 2.0, size=(n, 1))
    return centre + d * r


def straight_paths(
    solver: IKSolver, n_paths: int, n_points: int, step_m: float, rng: np.random.Generator
) -> list[np.ndarray]:
    """Straight lines of ``n_points`` points ``step_m`` apart inside the workspace, each (P, 3).

    Each starts at FK of a random configuration away from singularities (the smallest singular
    value of its position Jacobian at least half the median over random configurations: near a
    singularity any IK needs large joint steps for a small motion) and heads towards the middle of
    the workspace, like a descent onto a colony.
    """
    kin = solver.kin
    q = kin.sample(4000, rng)
    pos, _, jp, _ = kin.fk_jacobian(q)
    assert jp is not None
    smin = np.linalg.svd(jp, compute_uv=False)[:, -1]
    good = np.flatnonzero(smin >= 0.5 * np.median(smin))
    mid = pos.mean(axis=0)
    paths = []
    for p0 in pos[rng.choice(good, size=min(n_paths, good.size), replace=False)]:
        d = mid - p0
        norm = float(np.linalg.norm(d))
        d = d / norm if norm > 1e-9 else np.array([0.0, 0.0, -1.0])
        paths.append(p0 + np.arange(n_points)[:, None] * step_m * d)
    return paths


def down_targets(
    solver: IKSolver, n: int, rng: np.random.Generator, tolerance_rad: float
) -> np.ndarray:
    """``n`` points (n, 3) [m] that the tip reaches with its tool axis straight down.

    Rejection sampling in joint space (no solver involved): FK of uniform configurations whose
    tool axis lies within ``tolerance_rad`` of straight down. Fewer than ``n`` (maybe none) when
    such configurations are rare.
    """
    kin = solver.kin
    found: list[np.ndarray] = []
    total = 0
    for _ in range(20):
        q = kin.sample(50_000, rng)
        keep = kin.tool_pitch(q, solver.pitch_axis) <= tolerance_rad
        found.append(kin.fk(q[keep]))
        total += int(keep.sum())
        if total >= n:
            break
    return np.concatenate(found)[:n]


def evaluate_down(
    solver: IKSolver,
    n: int,
    rng: np.random.Generator,
    options: SolveOptions | None = None,
    n_latency: int = 100,
) -> dict[str, Any]:
    """Figures for targets solved with the approach constraint (syringe straight down).

    The raw answer is the heaviest mode of the MDN (at pitch 0 for a pitch-conditioned MDN).
    Returns ``down_n_targets``, ``down_success_rate_0_1mm``, ``down_raw_error_mm_median``,
    ``down_raw_error_mm_p90``, ``down_error_mm_max``, ``down_approach_error_deg_max``,
    ``down_latency_ms_median``.
    """
    from dataclasses import replace

    opt = replace(options or SolveOptions(), approach=True)
    targets = down_targets(solver, n, rng, opt.approach_tolerance_rad)
    if len(targets) == 0:
        return {"down_n_targets": 0}
    res = solver.solve(targets, opt)
    assert res.approach_error_rad is not None
    ok = res.ok & (res.error_m <= 1e-4)
    lat = []
    for i in range(min(n_latency, len(targets))):
        t = time.perf_counter()
        solver.solve(targets[i : i + 1], opt)
        lat.append(time.perf_counter() - t)
    return {
        "down_n_targets": len(targets),
        "down_success_rate_0_1mm": float(ok.mean()),
        "down_raw_error_mm_median": float(np.median(res.raw_error_m) * 1e3),
        "down_raw_error_mm_p90": float(np.percentile(res.raw_error_m, 90) * 1e3),
        "down_error_mm_max": float(res.error_m.max() * 1e3),
        "down_approach_error_deg_max": float(np.degrees(res.approach_error_rad[ok].max()))
        if ok.any() else None,
        "down_latency_ms_median": float(np.median(lat) * 1e3),
    }


def evaluate(
    solver: IKSolver,
    n: int = 1000,
    seed: int = 12345,
    n_outside: int | None = None,
    n_latency: int = 200,
    n_paths: int = 20,
    path_points: int = 15,
    options: SolveOptions | None = None,
    n_down: int = 300,
) -> dict[str, Any]:
    """All figures of ``colonypick ik eval`` (see the module docstring).

    ``n_down`` targets are also solved with the approach constraint (tool axis straight down,
    how the picker asks), see :func:`evaluate_down`; their figures have the prefix ``down_``.

    Returns:
        a dict with ``success_rate_0_1mm``, ``success_rate_1mm``, ``raw_error_mm_median``,
        ``error_mm_median``, ``error_mm_p99``, ``error_mm_max``, ``joint_error_deg_median``,
        ``latency_ms_median``, ``throughput_per_s``, ``unreachable_rejected_rate``,
        ``path_max_joint_step_deg``, ``n_targets``, ``down_raw_error_mm_median``,
        ``down_success_rate_0_1mm`` (and a few more).
    """
    opt = options or SolveOptions()
    kin = solver.kin
    rng = np.random.default_rng(seed)
    q_true = kin.sample(n, rng)
    targets = kin.fk(q_true)

    t0 = time.perf_counter()
    res = solver.solve(targets, opt)
    batch_s = time.perf_counter() - t0
    err_mm = res.error_m * 1e3
    ok_01 = res.ok & (res.error_m <= 1e-4)
    within_1mm = res.error_m <= 1e-3
    rev = kin.revolute_mask
    joint_err = np.abs(res.joints - q_true)[:, rev] if rev.any() else np.zeros((n, 0))
    joint_err_deg = float(np.degrees(np.median(joint_err))) if joint_err.size else None

    raw_best = raw_true_pitch = None
    if solver.net is not None:
        _, mu, _, _ = solver._propose(targets, opt, None)
        k = mu.shape[1]
        mode_err = np.linalg.norm(
            kin.fk(mu.reshape(-1, kin.n)).reshape(n, k, 3) - targets[:, None, :], axis=2
        )
        raw_best = float(np.median(mode_err.min(axis=1)) * 1e3)
        if solver.conditioned:
            # Oracle figure: the heaviest mode at the pitch of the generating configuration.
            pitch = kin.tool_pitch(q_true, solver.pitch_axis)
            raw_q = solver.net.predict(targets, pitch)
            raw_true_pitch = float(np.median(np.linalg.norm(kin.fk(raw_q) - targets, axis=1)) * 1e3)

    lat = []
    for i in range(min(n_latency, n)):
        t = time.perf_counter()
        solver.solve(targets[i : i + 1], opt)
        lat.append(time.perf_counter() - t)

    n_out = n if n_outside is None else n_outside
    out = outside_targets(solver, n_out, rng)
    res_out = solver.solve(out, opt)
    rejected = float(np.mean(~res_out.ok)) if n_out else 1.0

    max_step = 0.0
    path_ok = 0
    path_total = 0
    for path in straight_paths(solver, n_paths, path_points, 1e-3, rng):
        r = solver.solve_path(path, opt)
        path_total += len(path)
        path_ok += int(r.ok.sum())
        q = r.joints[r.ok]
        if len(q) > 1:
            steps = np.abs(np.diff(q, axis=0))
            steps = steps[:, rev] if rev.any() else steps
            if steps.size:
                max_step = max(max_step, float(np.degrees(steps.max())))

    down = evaluate_down(solver, n_down, rng, opt, n_latency=min(n_latency, 100)) if n_down else {}

    figures = {
        "robot": kin.robot_name,
        "tip_link": kin.tip_link,
        "n_joints": kin.n,
        "success_rate_0_1mm": float(ok_01.mean()),
        "success_rate_1mm": float(within_1mm.mean()),
        "raw_error_mm_median": float(np.median(res.raw_error_m) * 1e3),
        "raw_best_mode_error_mm_median": raw_best,
        "raw_true_pitch_error_mm_median": raw_true_pitch,
        "error_mm_median": float(np.median(err_mm)),
        "error_mm_p99": float(np.percentile(err_mm, 99)),
        "error_mm_max": float(err_mm.max()),
        "joint_error_deg_median": joint_err_deg,
        "latency_ms_median": float(np.median(lat) * 1e3),
        "latency_ms_p99": float(np.percentile(lat, 99) * 1e3),
        "throughput_per_s": float(n / batch_s),
        "unreachable_rejected_rate": rejected,
        "path_max_joint_step_deg": max_step,
        "path_points_solved_rate": path_ok / path_total if path_total else None,
        "fallback_targets": int(res.stats.get("fallback_targets", 0)),
        "n_targets": n,
        "n_outside": n_out,
        **down,
    }
    log.info("evaluation: %s", figures)
    return figures
