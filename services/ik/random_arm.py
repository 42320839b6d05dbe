"""Random serial arms as URDF text: robots nobody tuned the solver for.

Each arm has ``n_joints`` actuated joints (revolute, optionally one prismatic) with random link
offsets of 50-200 mm, random fixed rotations between them, random joint axes and limits, and a
tip link offset from the last joint. Used by the tests and the benchmark to check that the method
works for any URDF, not only the ones it was developed on.
"""

from __future__ import annotations

import numpy as np


def random_arm_urdf(n_joints: int, seed: int, prismatic: bool = False) -> str:
    """URDF text of a random ``n_joints`` arm with links ``link_0`` .. and tip link ``tip``.

    Args:
        n_joints: number of actuated joints (>= 1).
        seed: random seed (the same seed gives the same arm).
        prismatic: make one joint (not the first) prismatic with 0-150 mm travel.
    """
    rng = np.random.default_rng(seed)
    axes = ["1 0 0", "0 1 0", "0 0 1"]
    pri = int(rng.integers(1, n_joints)) if prismatic and n_joints > 1 else -1
    parts = [f'<robot name="random_arm_{n_joints}j_{seed}">', '<link name="link_0"/>']
    for i in range(n_joints):
        length = rng.uniform(0.05, 0.2) if i else rng.uniform(0.05, 0.1)
        offset = rng.normal(size=3)
        offset[2] = abs(offset[2]) + 0.5
        offset = offset / np.linalg.norm(offset) * length
        rpy = rng.uniform(-np.pi, np.pi, size=3) * (0.5 if i else 0.0)
        axis = axes[2] if i == 0 else axes[int(rng.integers(0, 3))]
        if i == pri:
            kind, lo, hi = "prismatic", 0.0, 0.15
        else:
            span = rng.uniform(np.radians(60), np.radians(170))
            kind, lo, hi = "revolute", -span, span
        parts.append(
            f'<joint name="joint_{i + 1}" type="{kind}">'
            f'<parent link="link_{i}"/><child link="link_{i + 1}"/>'
            f'<origin xyz="{offset[0]:.5f} {offset[1]:.5f} {offset[2]:.5f}" '
            f'rpy="{rpy[0]:.5f} {rpy[1]:.5f} {rpy[2]:.5f}"/>'
            f'<axis xyz="{axis}"/>'
            f'<limit lower="{lo:.5f}" upper="{hi:.5f}" effort="10" velocity="2"/></joint>'
        )
        parts.append(f'<link name="link_{i + 1}"/>')
    tip = rng.normal(size=3)
    tip = tip / np.linalg.norm(tip) * rng.uniform(0.03, 0.1)
    parts.append(
        f'<joint name="tip_joint" type="fixed"><parent link="link_{n_joints}"/>'
        f'<child link="tip"/><origin xyz="{tip[0]:.5f} {tip[1]:.5f} {tip[2]:.5f}" rpy="0 0 0"/>'
        "</joint>"
    )
    parts.append('<link name="tip"/></robot>')
    return "\n".join(parts)
