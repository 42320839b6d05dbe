"""IK acceptance at the tolerance: targets just outside the workspace are `unreachable`.

The workspace's edge is found from the URDF, not hard-coded: for a direction ``u`` the support
point ``p*`` maximises ``u . FK(q)`` over the joint limits, so every point ``p* + d u`` (d > 0) lies
outside the workspace, however the solver works; likewise every point farther from the base
origin than the maximal FK distance ``R``. Targets 0.1-1 % past ``R`` and 2 / 4 mm past a support
point are refused, through the ik service's handler with its default tolerance (0.1 mm); points
on and just inside those edges are solved within it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from colonypick.schemas.common import Point3
from colonypick.schemas.ik import SolveRequest
from colonypick.services.ik.config import IKConfig
from colonypick.services.ik.kinematics import Kinematics
from colonypick.services.ik.service import IKHandlers
from colonypick.services.ik.solver import IKSolver


@pytest.fixture(scope="module")
def handlers() -> IKHandlers:
    return IKHandlers.from_config(IKConfig())


@pytest.fixture(scope="module")
def solver(handlers: IKHandlers) -> IKSolver:
    return handlers.default


def _maximise(kin: Kinematics, f, starts: np.ndarray) -> tuple[float, np.ndarray]:
    """max f(FK(q)) over the joint limits from several starts (bounded quasi-Newton)."""
    bounds = list(zip(kin.lower, kin.upper, strict=True))
    best_v, best_q = -np.inf, starts[0]
    for q0 in starts:
        r = minimize(lambda q: -f(kin.fk(q)), q0, method="L-BFGS-B", bounds=bounds,
                     options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 500})
        if -r.fun > best_v:
            best_v, best_q = -r.fun, r.x
    return float(best_v), best_q


def _starts(kin: Kinematics, f, n: int = 4, pool: int = 4000) -> np.ndarray:
    q = kin.sample(pool, np.random.default_rng(3))
    v = np.array([f(p) for p in kin.fk(q)])
    return q[np.argsort(v)[-n:]]


def _reach(kin: Kinematics) -> tuple[float, np.ndarray]:
    """(R, p*): the largest distance of the tip from the base origin and where it is."""
    r, q = _maximise(kin, np.linalg.norm, _starts(kin, np.linalg.norm))
    return r, kin.fk(q)


def _support(kin: Kinematics, u: np.ndarray) -> np.ndarray:
    """The workspace point farthest along ``u``."""
    f = lambda p: float(u @ p)  # noqa: E731
    _, q = _maximise(kin, f, _starts(kin, f))
    return kin.fk(q)


def _answer(handlers: IKHandlers, points: np.ndarray):
    req = SolveRequest(
        targets=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in points],
        allow_partial=True,
    )
    return handlers.solve(req).results


def _directions() -> list[np.ndarray]:
    out = []
    for az in (-1.2, -0.4, 0.0, 0.7, 1.3):
        for el in (-0.5, 0.0, 0.6):
            out.append(np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]))
    return out


def test_the_reach_is_the_maximum_of_fk_over_the_joint_limits(solver):
    kin = solver.kin
    r, p = _reach(kin)
    dist = np.linalg.norm(kin.fk(kin.sample(20000, np.random.default_rng(11))), axis=1)
    assert dist.max() <= r + 1e-9  # no sampled pose beats the optimum
    assert 0.1 < r < 1.0 and dist.max() > 0.97 * r
    assert np.linalg.norm(p) == pytest.approx(r, abs=1e-9)


@pytest.mark.parametrize("past", [0.001, 0.002, 0.005, 0.01])
def test_targets_a_fraction_of_a_percent_past_the_reach_are_unreachable(handlers, solver, past):
    r, p = _reach(solver.kin)
    target = p * (1 + past)
    assert np.linalg.norm(target) - r > 1e-4  # even 0.1 % is more than the tolerance out
    (res,) = _answer(handlers, target[None])
    assert res.solution is None and res.error is not None
    assert res.error.code == "unreachable"
    assert res.error.details["best_error_m"] >= np.linalg.norm(target) - r - 1e-9


def test_targets_2_and_4_mm_outside_the_workspace_are_all_unreachable(handlers, solver):
    kin = solver.kin
    targets = []
    for u in _directions():
        edge = _support(kin, u)
        targets += [edge + 0.002 * u, edge + 0.004 * u]
    results = _answer(handlers, np.array(targets))
    codes = [r.error.code if r.error else "ok" for r in results]
    assert codes == ["unreachable"] * len(targets)
    for r in results:  # no closer than the half-space allows
        assert r.error is not None and r.error.details["best_error_m"] >= 0.002 - 1e-6


def test_targets_a_quarter_millimetre_outside_are_unreachable_at_a_tenth_of_a_millimetre(
    handlers, solver
):
    # 2.5x the default tolerance: an acceptance loosened even 3x answers these ok
    kin = solver.kin
    targets = []
    for u in _directions():
        edge = _support(kin, u)
        targets.append(edge + 0.00025 * u)
    results = _answer(handlers, np.array(targets))
    codes = [r.error.code if r.error else "ok" for r in results]
    assert codes == ["unreachable"] * len(targets)
    for r in results:  # no closer than the half-space allows
        assert r.error is not None and r.error.details["best_error_m"] >= 0.00025 - 1e-6


def test_targets_on_and_just_inside_the_edge_are_solved_within_the_tolerance(handlers, solver):
    kin = solver.kin
    _r, p = _reach(kin)
    inside = [p * (1 - 0.001), p * (1 - 0.01)]
    for u in _directions()[::2]:
        edge = _support(kin, u)
        inside += [edge - 0.001 * u, edge - 0.004 * u]
    results = _answer(handlers, np.array(inside))
    bad = [(i, r.error.message) for i, r in enumerate(results) if r.error is not None]
    assert not bad
    for res, x in zip(results, inside, strict=True):
        sol = res.solution
        assert sol is not None and sol.error_m <= 1e-4
        q = np.array([sol.joints[n] for n in kin.chain_names])
        assert np.linalg.norm(kin.fk(q) - x) <= 1e-4  # the answer's own FK, not its claim
        assert kin.within_limits(q).all()
