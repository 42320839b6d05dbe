"""How far an uncalibrated imperfect arm misses: the tip error over the plate, from the rig model.

    python bench/rig_arm.py [--seeds 1 2 3] [--json]

For points on the default scene's dish (a 5 x 5 grid, 30 mm about its centre, in the agar
plane) the nominal model's joints (least-squares IK on the shipped URDF, needle vertical) go
through a drawn rig's servo plant (`colonypick.sim.rig.ServoPlant`, arriving from above and from
below) and its true URDF; the figure is the distance, in the agar plane, from the true tip to
the planned point. Split: the servos (zero, gain, backlash), the links, and the backlash alone
about its mean (what a joint-map calibration cannot take out while joints arrive from either
side; arriving always from one side, ``arm: approach_from: below``, makes it a constant zero
offset per joint, which calibration absorbs). With --json the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from colonypick.robots import urdf
from colonypick.services.arm.jointmap import JointMap
from colonypick.sim import rig as R  # noqa: N812 - as in rig.py's maths

NOMINAL = urdf("reference_arm").read_text()
JOINTS = list(R.SERVO_JOINTS)
CENTRE = (0.18, 0.0)  # the default scene's dish
AGAR_Z = 0.010


def plate_points() -> list[np.ndarray]:
    """The grid of planned points [m]."""
    steps = np.linspace(-0.03, 0.03, 5)
    return [
        np.array([CENTRE[0] + x, CENTRE[1] + y, AGAR_Z])
        for x in steps
        for y in steps
        if x * x + y * y <= 0.035**2
    ]


def ik(kin: R.Kinematics, p: np.ndarray) -> dict[str, float]:
    """Joints putting the nominal tip at `p` with the needle vertical."""

    def res(q: np.ndarray) -> np.ndarray:
        t = kin.pose(dict(zip(JOINTS, q, strict=True)), "syringe_tip")
        return np.r_[(t[:3, 3] - p) * 1000, (t[:3, 2] @ np.array([0, 0, -1.0]) - 1) * 100]

    lo, hi = [-1.57] * 4, [1.57, 1.57, 1.309, 1.57]
    s = least_squares(res, [0.0, -0.3, 0.9, 0.5], bounds=(lo, hi))
    if np.linalg.norm(res(s.x)[:3]) > 0.01:
        raise RuntimeError(f"IK did not reach {p}")
    return dict(zip(JOINTS, (float(v) for v in s.x), strict=True))


def true_joints(rig: R.RigErrors, jm: JointMap, q: dict[str, float], side: int) -> dict[str, float]:
    """Where `rig`'s joints really go for the nominal `q`, arriving from `side` (+1: below)."""
    plant = R.ServoPlant(rig)
    out = {}
    for n in JOINTS:
        cal = jm.joints[n]
        deg = cal.to_servo(q[n])
        plant.command(n, deg - side * 5.0)
        plant.command(n, deg)
        out[n] = cal.from_servo(plant.servo_deg(n) or deg)
    return out


def one_seed(seed: int, points: list[np.ndarray], sols: list[dict[str, float]]) -> dict[str, float]:
    """The figures of one drawn rig [mm]."""
    rig = R.draw_rig("realistic", seed)
    jm = JointMap.load()
    parts = {
        "all": rig,
        "servos": rig.model_copy(update={"links_mm": {}}),
        "links": rig.model_copy(update={"joints": {}}),
    }
    out: dict[str, float] = {"seed": seed}
    for label, r in parts.items():
        kin = R.Kinematics(R.true_urdf(NOMINAL, r))
        errs = [
            1000 * float(np.linalg.norm((kin.point(true_joints(r, jm, q, side)) - p)[:2]))
            for p, q in zip(points, sols, strict=True)
            for side in (+1, -1)
        ]
        out[f"{label}_mean_mm"] = float(np.mean(errs))
        out[f"{label}_max_mm"] = float(np.max(errs))
    play = R.RigErrors(
        joints={n: R.JointError(backlash_deg=rig.joint(n).backlash_deg) for n in JOINTS}
    )
    kin = R.Kinematics(NOMINAL)
    half = []
    for q in sols:
        below = kin.point(true_joints(play, jm, q, +1))[:2]
        above = kin.point(true_joints(play, jm, q, -1))[:2]
        half.append(500 * float(np.linalg.norm(below - above)))
    out["backlash_about_mean_mm"] = float(np.mean(half))
    return out


def main() -> int:
    """Print the figures per seed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    kin = R.Kinematics(NOMINAL)
    points = plate_points()
    sols = [ik(kin, p) for p in points]
    rows = [one_seed(s, points, sols) for s in args.seeds]
    for r in rows:
        print(
            f"seed {r['seed']}: uncalibrated {r['all_mean_mm']:.2f} mm mean "
            f"({r['all_max_mm']:.2f} max) over {len(points)} points x 2 sides; servos "
            f"{r['servos_mean_mm']:.2f}, links {r['links_mean_mm']:.2f}; backlash about its mean "
            f"{r['backlash_about_mean_mm']:.2f} mm"
        )
    if args.json:
        print(json.dumps({"points": len(points), "seeds": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
