"""``colonypick serve ik``: ik/solve, ik/fk and ik/info over Zenoh.

The handlers are plain methods of :class:`IKHandlers` (request model -> reply model, raising
``ServiceError`` for typed errors), so tests can call them directly and over the bus alike.
Every answer of ik/solve is checked by FK; a target that cannot be reached within the tolerance is
``unreachable``, never a guess. Joints that do not move the tip (the syringe plunger) are not part
of a solution: the arm keeps them where they are.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

import numpy as np

from colonypick.schemas.common import MAX_POINTS, ErrorReply, Point3, Pose
from colonypick.schemas.ik import (
    FKReply,
    FKRequest,
    IKInfo,
    IKResult,
    IKSolution,
    JointInfo,
    SolveReply,
    SolveRequest,
)
from colonypick.services.common.args import bus_overrides
from colonypick.services.common.bus import ServiceError
from colonypick.services.common.config import load_config
from colonypick.services.common.geometry import (
    JOINT_LIMIT_TOLERANCE,
    JointLimitError,
    check_joint_limits,
)
from colonypick.services.common.service import Service, run_service
from colonypick.services.ik.config import IKConfig
from colonypick.services.ik.kinematics import Kinematics, KinematicsError
from colonypick.services.ik.solver import IKSolver, SolveOptions

log = logging.getLogger(__name__)


def quaternion_xyzw(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix (Shepperd's method)."""
    r = rot
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s,
                      0.25 * s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s,
                      (r[2, 1] - r[1, 2]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s,
                      (r[0, 2] - r[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s,
                      (r[1, 0] - r[0, 1]) / s])
    q = q / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_from_matrix(m: np.ndarray) -> Pose:
    """A 4x4 homogeneous matrix (base_T_link) as a wire ``Pose`` (position, xyzw, matrix)."""
    q = quaternion_xyzw(np.asarray(m[:3, :3], dtype=float))
    return Pose(
        position=(float(m[0, 3]), float(m[1, 3]), float(m[2, 3])),
        quaternion_xyzw=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        matrix=[[float(v) for v in row] for row in m],
    )


NEAR_SLACK = 0.2
"""How far past its URDF limits [rad or m] a `near` joint is clipped rather than refused."""


class IKHandlers:
    """The IK endpoints for one robot.

    Args:
        solvers: one solver per tip link, all of the same URDF; the first is the default tip.
        camera_link: link reported by ``ik/fk`` besides the tip when no links are asked for.
        approach_axis: the tool axis in the tip frame (approach constraint).
        max_targets: most targets per request.
        limit_tolerance: slack on the URDF limits that `ik/fk` joints must keep [rad or m]
            (`near` is clipped to the limits).
    """

    def __init__(
        self,
        solvers: list[IKSolver],
        camera_link: str = "camera_optical",
        approach_axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
        max_targets: int = MAX_POINTS,
        limit_tolerance: float = JOINT_LIMIT_TOLERANCE,
    ):
        if not solvers:
            raise ValueError("at least one solver")
        self.solvers = {s.kin.tip_link: s for s in solvers}
        self.default = solvers[0]
        self.kin: Kinematics = self.default.kin
        for s in solvers:
            if s.kin.urdf_sha256 != self.kin.urdf_sha256:
                raise KinematicsError("all IK models of a service must share one URDF")
        self.camera_link = camera_link
        self.approach_axis = approach_axis
        self.max_targets = max_targets
        self.limit_tolerance = limit_tolerance
        self.limits = {j.name: (j.lower, j.upper) for j in self.kin.joints}

    @classmethod
    def from_config(cls, cfg: IKConfig) -> IKHandlers:
        """Load the configured model folders."""
        solvers = [IKSolver.load(cfg.model, cfg.urdf)]
        solvers += [IKSolver.load(m, cfg.urdf) for m in cfg.resolved_extra_models()]
        return cls(solvers, cfg.camera_link, cfg.approach_axis, cfg.max_targets,
                   cfg.limit_tolerance)

    def check_limits(self, joints: dict[str, float], tolerance: float | None = None) -> None:
        """Refuse joints outside their URDF limits as `arm/move` does (`check_joint_limits`).

        Raises:
            ServiceError: ``invalid_request`` (an unknown joint, not a finite number),
                ``out_of_limits`` (outside the URDF limits; details name the joint, the value
                and the limits).
        """
        try:
            check_joint_limits(joints, self.limits,
                               self.limit_tolerance if tolerance is None else tolerance)
        except JointLimitError as exc:
            raise ServiceError(exc.code, exc.message, exc.details) from None

    # --------------------------------------------------------------------------------- solve

    def _near(self, kin: Kinematics, near: dict[str, float] | None) -> np.ndarray | None:
        if near is None:
            return None
        unknown = sorted(set(near) - set(kin.joint_names))
        if unknown:
            raise ServiceError(
                "invalid_request",
                f"near names unknown joints {unknown}",
                {"joints": kin.joint_names},
            )
        missing = [n for n in kin.chain_names if n not in near]
        if missing:
            raise ServiceError(
                "invalid_request", f"near lacks the chain joints {missing}",
                {"chain_joints": kin.chain_names},
            )
        q = np.array([near[n] for n in kin.chain_names], dtype=float)
        if not np.all(np.isfinite(q)):
            raise ServiceError("invalid_request", "near joints must be finite numbers")
        # `near` is a preference, not a motion: a hint a little past a limit (an arm whose
        # calibrated home lies just outside its URDF) is clipped to the limits; one further off
        # than NEAR_SLACK is no joint value of this arm (1e308) and refused as ik/fk refuses it
        free = (-np.inf, np.inf)
        lims = {n: self.limits.get(n, free) for n in kin.chain_names}
        self.check_limits({n: v for n, v in near.items() if n in self.limits},
                          tolerance=NEAR_SLACK)  # fmt: skip
        lo = np.array([lims[n][0] for n in kin.chain_names], dtype=float)
        hi = np.array([lims[n][1] for n in kin.chain_names], dtype=float)
        return np.clip(q, lo, hi)

    def solve(self, req: SolveRequest) -> SolveReply:
        """ik/solve: checked joints for each target (or ``unreachable``)."""
        t0 = time.perf_counter()
        tip = req.tip or self.default.kin.tip_link
        solver = self.solvers.get(tip)
        if solver is None:
            raise ServiceError(
                "invalid_request",
                f"no IK model for tip link {tip!r}",
                {"tips": sorted(self.solvers)},
            )
        if len(req.targets) > self.max_targets:
            raise ServiceError(
                "invalid_request", f"at most {self.max_targets} targets per request"
            )
        kin = solver.kin
        x = np.array([p.as_tuple() for p in req.targets], dtype=float)
        opt = SolveOptions(
            tolerance_m=req.tolerance_m,
            near=self._near(kin, req.near),
            approach_axis=self.approach_axis,
        )
        if req.approach is not None and req.approach.axis_down:
            opt.approach = True
            opt.approach_tolerance_rad = req.approach.tolerance_rad
        try:
            res = solver.solve_path(x, opt) if opt.near is not None else solver.solve(x, opt)
        except KinematicsError as exc:
            raise ServiceError("invalid_request", exc.message, exc.details) from exc
        results = []
        failed = []
        for i, target in enumerate(req.targets):
            if res.ok[i]:
                q = res.joints[i]
                sol = IKSolution(
                    joints={n: float(v) for n, v in zip(kin.chain_names, q, strict=True)},
                    reached=Point3(
                        x=float(res.reached[i, 0]), y=float(res.reached[i, 1]),
                        z=float(res.reached[i, 2]), frame="base",
                    ),
                    error_m=float(res.error_m[i]),
                    raw_error_m=float(res.raw_error_m[i]),
                    mode=int(res.mode[i]),
                    mode_weight=float(res.mode_weight[i]),
                    approach_error_rad=(
                        float(res.approach_error_rad[i])
                        if res.approach_error_rad is not None
                        else None
                    ),
                )
                results.append(IKResult(target=target, solution=sol))
            else:
                failed.append(i)
                best = float(res.error_m[i])
                msg = (
                    f"target ({target.x * 1e3:.1f}, {target.y * 1e3:.1f}, {target.z * 1e3:.1f}) mm "
                    f"cannot be reached within {req.tolerance_m * 1e3:.3f} mm "
                    f"(closest {best * 1e3:.3f} mm)"
                )
                details: dict[str, Any] = {"index": i, "best_error_m": best}
                if res.approach_error_rad is not None:
                    details["best_approach_error_rad"] = float(res.approach_error_rad[i])
                    msg += " with the tool axis pointing down"
                results.append(
                    IKResult(
                        target=target,
                        error=ErrorReply(code="unreachable", message=msg, details=details),
                    )
                )
        if failed and not req.allow_partial:
            first = results[failed[0]].error
            assert first is not None
            raise ServiceError(
                "unreachable",
                first.message if len(failed) == 1 else f"{len(failed)} targets unreachable; "
                f"first: {first.message}",
                {"indices": failed, "best_error_m": [float(res.error_m[i]) for i in failed]},
            )
        return SolveReply(results=results, latency_ms=(time.perf_counter() - t0) * 1e3)

    # ------------------------------------------------------------------------------------ fk

    def fk(self, req: FKRequest) -> FKReply:
        """ik/fk: base_T_link of the asked links (default: the tip and the camera)."""
        kin = self.kin
        unknown = sorted(set(req.joints) - set(kin.joint_names))
        if unknown:
            raise ServiceError(
                "invalid_request", f"unknown joints {unknown}", {"joints": kin.joint_names}
            )
        self.check_limits(req.joints)
        q = np.array([req.joints.get(n, 0.0) for n in kin.joint_names], dtype=float)
        if not np.all(np.isfinite(q)):
            raise ServiceError("invalid_request", "joints must be finite numbers")
        links = req.links
        if not links:
            links = [kin.tip_link]
            if self.camera_link in kin.pk_chain().get_link_names():
                links.append(self.camera_link)
        try:
            mats = kin.link_poses(q, links)
        except KinematicsError as exc:
            raise ServiceError("invalid_request", exc.message, exc.details) from exc
        return FKReply(poses={name: pose_from_matrix(m) for name, m in mats.items()})

    # ---------------------------------------------------------------------------------- info

    def info(self) -> IKInfo:
        """The robot, its joints and the model's figures."""
        kin = self.kin
        import yourdfpy  # noqa: F401 - the kinematics already parsed it

        velocities = _velocities(kin.urdf_text)
        metrics = {
            k: float(v)
            for k, v in self.default.metrics.items()
            if isinstance(v, int | float) and not isinstance(v, bool)
        }
        return IKInfo(
            robot=kin.robot_name,
            urdf_sha256=kin.urdf_sha256,
            base_link=kin.base_link,
            tip_link=kin.tip_link,
            joints=[
                JointInfo(
                    name=j.name,
                    kind=j.type,
                    lower=j.lower,
                    upper=j.upper,
                    velocity=velocities.get(j.name),
                    masked=j.name in kin.masked,
                )
                for j in kin.joints
            ],
            links=list(kin.pk_chain().get_link_names()),
            metrics=metrics,
        )


def _velocities(text: str) -> dict[str, float]:
    from lxml import etree

    out = {}
    for j in etree.fromstring(text.encode("utf-8")).iter("joint"):
        lim = j.find("limit")
        if lim is not None and lim.get("velocity") is not None:
            out[j.get("name")] = float(lim.get("velocity"))
    return out


def load(args: argparse.Namespace) -> IKConfig:
    """The ik config from `--config`, the environment and the bus flags."""
    return load_config(IKConfig, getattr(args, "config", None), "ik", bus_overrides(args))


def setup(svc: Service, cfg: IKConfig) -> IKHandlers:
    """Load the IK models and declare ik/solve and ik/fk on `svc`."""
    handlers = IKHandlers.from_config(cfg)
    svc.answer("solve", handlers.solve, workers=cfg.workers)
    svc.answer("fk", handlers.fk, workers=cfg.workers)
    info = handlers.info().model_dump(exclude={"schema_version"})
    svc.info_extra = lambda: info
    log.info(
        "ik: %s, tip %s, model %s", handlers.kin.robot_name, handlers.kin.tip_link, cfg.model
    )
    return handlers


def main(args: argparse.Namespace) -> int:
    """Entry of ``colonypick serve ik`` (args: config, connect, listen, station, mode)."""
    return run_service("ik", load(args), setup)
