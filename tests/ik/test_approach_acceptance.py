"""IK acceptance of the approach: a target the arm reaches only tilted is refused when the syringe
must point down, and solved when it need not.

At the workspace's outer edge (the arm stretched out level, from tests/ik/test_acceptance.py's
support point) the tip can be reached, but not with the syringe vertical: the approach check is
what refuses it. Mutation testing (`make mutants`) found that check inverted without a test
failing.
"""

from __future__ import annotations

import numpy as np

from colonypick.services.ik.solver import IKSolver, SolveOptions
from tests.ik.test_acceptance import _support, handlers, solver  # noqa: F401 (fixtures)


def test_the_stretched_out_edge_is_reached_only_without_the_downward_approach(
    solver: IKSolver,  # noqa: F811
) -> None:
    u = np.array([1.0, 0.0, 0.0])
    p = _support(solver.kin, u) - 0.0005 * u  # half a millimetre inside the edge
    free = solver.solve(p[None, :], SolveOptions(approach=False))
    assert bool(free.ok[0]) and float(free.error_m[0]) <= 1e-4
    down = solver.solve(p[None, :], SolveOptions(approach=True))
    assert not bool(down.ok[0])
    assert down.approach_error_rad is not None
    assert float(down.approach_error_rad[0]) > SolveOptions().approach_tolerance_rad
