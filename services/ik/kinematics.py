"""Kinematics of any URDF arm: the chain from the base to a named tip link, batched FK.

Two implementations of the same forward kinematics live here, and the tests hold them equal:

* :meth:`Kinematics.fk_torch` and :meth:`Kinematics.link_poses` use pytorch-kinematics (any link of
  the whole robot, CPU or CUDA, batched). They make the dataset and answer ``ik/fk``.
* :meth:`Kinematics.fk` and :meth:`Kinematics.fk_jacobian` are a small hand-written batched numpy
  chain (fixed origins, Rodrigues rotations, the geometric Jacobian). They run inside the solver's
  damped-least-squares loop, where a few microseconds per call matter more than a GPU.

Joints of the robot that are not on the path from the base to the tip (the syringe plunger of the
reference arm) do not move the tip: they are *masked*, i.e. left out of the chain the solver works
on and carried through unchanged in full joint vectors.

Units: metres and radians (prismatic joints in metres).
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

#: Range given to continuous (unlimited revolute) joints, radians.
CONTINUOUS_RANGE = (-math.pi, math.pi)


class KinematicsError(ValueError):
    """A URDF or request the kinematics cannot work with; ``code`` is an ``ErrorCode``."""

    def __init__(self, message: str, code: str = "invalid_request", details: Any = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details


class UrdfError(KinematicsError):
    """The URDF does not parse, lacks the link, has no movable joint or a joint without limits."""


@dataclass(frozen=True)
class JointInfo:
    """One actuated joint of the robot.

    ``lower``/``upper`` in rad (revolute) or m (prismatic); ``axis`` a unit 3-vector in the
    joint frame.
    """

    name: str
    type: str
    lower: float
    upper: float
    axis: tuple[float, float, float]

    @property
    def revolute(self) -> bool:
        """True for revolute and continuous joints (angles), False for prismatic (lengths)."""
        return self.type in ("revolute", "continuous")


def urdf_sha256(text: str) -> str:
    """Hex SHA-256 of the URDF text (identifies the robot a dataset or model belongs to)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis, (..., 3) x (..., 3) -> (..., 3).

    Several times faster than ``np.cross`` on the small batches of the solver loop.
    """
    return np.einsum("ijk,...j,...k->...i", _LEVI_CIVITA, a, b)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _parse(text: str) -> Any:
    import yourdfpy

    if not text.strip():
        raise UrdfError("the URDF is empty")
    try:
        # Validate it is XML first: yourdfpy falls back to a lenient parser on broken XML.
        from lxml import etree

        etree.fromstring(text.encode("utf-8"))
        urdf = yourdfpy.URDF.load(
            io.BytesIO(text.encode("utf-8")), load_meshes=False, build_scene_graph=False
        )
    except Exception as exc:  # lxml, yourdfpy and KeyError alike: the file is not a URDF
        raise UrdfError(f"the URDF does not parse: {exc}") from exc
    if urdf.robot is None or not urdf.robot.links:
        raise UrdfError("the URDF has no links")
    return urdf


class Kinematics:
    """The serial chain of a URDF robot from its root link to ``tip_link``.

    Attributes:
        robot_name: the URDF ``<robot name>``.
        urdf_text, urdf_sha256: the URDF and its hash.
        joints: every actuated joint of the robot, in pytorch-kinematics order (the order of full
            joint vectors, e.g. the reference arm's servo channels 0-4).
        chain_joints: the actuated joints between root and tip, root first (the solver's vector).
        chain_index: index of each chain joint inside ``joints``.
        masked: names of actuated joints that do not move the tip.
        lower, upper: limits of the chain joints, shape (n,).
    """

    def __init__(self, urdf_text: str, tip_link: str, base_link: str | None = None):
        self.urdf_text = urdf_text
        self.urdf_sha256 = urdf_sha256(urdf_text)
        urdf = _parse(urdf_text)
        robot = urdf.robot
        self.robot_name: str = robot.name or "robot"
        links = {link.name for link in robot.links}
        if tip_link not in links:
            raise UrdfError(
                f"the URDF has no link named {tip_link!r}",
                details={"links": sorted(links)},
            )
        child_of = {j.child: j for j in robot.joints}
        roots = sorted(links - set(child_of))
        if len(roots) != 1:
            raise UrdfError(f"the URDF must have exactly one root link, found {roots}")
        self.root_link = roots[0]
        self.base_link = base_link or roots[0]
        if self.base_link not in links:
            raise UrdfError(f"the URDF has no link named {self.base_link!r}")
        self.tip_link = tip_link

        # Every actuated joint (the full vector), with limits checked.
        joint_by_name = {j.name: j for j in robot.joints}
        self.joints: list[JointInfo] = []
        for name in self._pk_joint_order(urdf_text):
            self.joints.append(self._joint_info(joint_by_name[name]))
        self.joint_names = [j.name for j in self.joints]

        # Path tip -> base, then reversed.
        path = []
        link = tip_link
        while link != self.base_link:
            if link not in child_of:
                raise UrdfError(f"link {tip_link!r} is not below {self.base_link!r}")
            joint = child_of[link]
            path.append(joint)
            link = joint.parent
        path.reverse()

        # The numpy chain: a list of (origin 4x4, kind, axis) segments.
        self._segments: list[tuple[np.ndarray, str, np.ndarray]] = []
        chain_names = []
        for joint in path:
            origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)
            if joint.type in ("revolute", "continuous", "prismatic"):
                if joint.mimic is not None:
                    raise UrdfError(f"joint {joint.name!r} is a mimic joint (not supported)")
                info = self.joints[self.joint_names.index(joint.name)]
                self._segments.append((origin, info.type, np.asarray(info.axis)))
                chain_names.append(joint.name)
            elif joint.type == "fixed":
                self._segments.append((origin, "fixed", np.zeros(3)))
            else:
                raise UrdfError(f"joint {joint.name!r} of type {joint.type!r} is not supported")
        if not chain_names:
            raise UrdfError(
                f"the chain from {self.base_link!r} to {tip_link!r} has no movable joint"
            )
        self.chain_joints = [self.joints[self.joint_names.index(n)] for n in chain_names]
        self.chain_names = chain_names
        self.chain_index = np.array([self.joint_names.index(n) for n in chain_names])
        self.masked = [n for n in self.joint_names if n not in chain_names]
        self.lower = np.array([j.lower for j in self.chain_joints])
        self.upper = np.array([j.upper for j in self.chain_joints])
        self.revolute_mask = np.array([j.revolute for j in self.chain_joints])
        self.full_lower = np.array([j.lower for j in self.joints])
        self.full_upper = np.array([j.upper for j in self.joints])
        self._build_arrays()
        self._pk_chain: Any = None
        self._pk_serial: Any = None
        self._pk_key: tuple[str, str] | None = None
        log.debug(
            "kinematics of %s: %d chain joints to %s, masked %s",
            self.robot_name, self.n, tip_link, self.masked,
        )

    @classmethod
    def from_file(cls, path: str | Path, tip_link: str, base_link: str | None = None) -> Kinematics:
        """Load a URDF file; a missing file is a :class:`UrdfError`."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise UrdfError(f"cannot read the URDF {path}: {exc}") from exc
        return cls(text, tip_link, base_link)

    # ----------------------------------------------------------------------------------- parsing

    @staticmethod
    def _pk_joint_order(text: str) -> list[str]:
        import pytorch_kinematics as pk

        try:
            chain = pk.build_chain_from_urdf(text.encode("utf-8"))
        except Exception as exc:
            raise UrdfError(f"pytorch-kinematics cannot build the URDF: {exc}") from exc
        return list(chain.get_joint_parameter_names())

    @staticmethod
    def _joint_info(joint: Any) -> JointInfo:
        axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, float)
        norm = float(np.linalg.norm(axis))
        if not np.isfinite(norm) or norm < 1e-9:
            raise UrdfError(f"joint {joint.name!r} has a zero axis")
        axis = axis / norm
        if joint.type == "continuous":
            lower, upper = CONTINUOUS_RANGE
        else:
            lim = joint.limit
            if lim is None or lim.lower is None or lim.upper is None:
                raise UrdfError(f"joint {joint.name!r} ({joint.type}) has no limits")
            lower, upper = float(lim.lower), float(lim.upper)
            if not (np.isfinite(lower) and np.isfinite(upper)) or upper <= lower:
                raise UrdfError(
                    f"joint {joint.name!r} has no usable limits ({lower} .. {upper})"
                )
        return JointInfo(joint.name, joint.type, lower, upper, (axis[0], axis[1], axis[2]))

    # ----------------------------------------------------------------------------- properties

    @property
    def n(self) -> int:
        """Number of chain (tip-moving) joints."""
        return len(self.chain_joints)

    @property
    def first_joint_position(self) -> np.ndarray:
        """Position (3,) [m] of the first chain joint's frame (it does not depend on the joints)."""
        return self._origins[0][:3, 3].copy()

    def to_full(self, q: np.ndarray, rest: np.ndarray | None = None) -> np.ndarray:
        """Chain joints (..., n) -> full joint vectors (..., N); masked joints from ``rest``.

        ``rest`` (N,) or (..., N) gives the masked joints (default: the middle of their limits,
        or 0 when 0 is within them).
        """
        q = np.asarray(q, dtype=float)
        if rest is None:
            rest = np.where(
                (self.full_lower <= 0) & (self.full_upper >= 0),
                0.0,
                0.5 * (self.full_lower + self.full_upper),
            )
        full = np.broadcast_to(np.asarray(rest, dtype=float), (*q.shape[:-1], len(self.joints)))
        full = full.copy()
        full[..., self.chain_index] = q
        return full

    def within_limits(self, q: np.ndarray, atol: float = 1e-9) -> np.ndarray:
        """Bool (...,): every chain joint of ``q`` (..., n) within its limits."""
        q = np.asarray(q)
        return np.all((q >= self.lower - atol) & (q <= self.upper + atol), axis=-1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` chain configurations drawn uniformly within the limits, shape (n, self.n)."""
        return rng.uniform(self.lower, self.upper, size=(n, self.n))

    # -------------------------------------------------------------------------- numpy chain

    def _build_arrays(self) -> None:
        # Merge fixed joints into the origin of the next movable joint (or the tip offset), so
        # the batched FK is n matrix products whatever the URDF's bookkeeping links.
        origins = []
        acc = np.eye(4)
        axes = []
        for origin, kind, axis in self._segments:
            acc = acc @ origin
            if kind == "fixed":
                continue
            origins.append(acc)
            axes.append(axis)
            acc = np.eye(4)
        self._origins = np.stack(origins)  # (n, 4, 4)
        self._tip_offset = acc  # (4, 4)
        self._axes = np.stack(axes)  # (n, 3)
        self._k1 = np.stack([_skew(a) for a in axes])  # (n, 3, 3)
        self._k2 = self._k1 @ self._k1
        self._rev = self.revolute_mask.astype(float)
        self._pri = 1.0 - self._rev

    def fk_jacobian(
        self, q: np.ndarray, with_jacobian: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Batched FK of the tip and its geometric Jacobian.

        Args:
            q: chain joints, shape (B, n).
            with_jacobian: compute the Jacobians too.

        Returns:
            p (B, 3) tip position [m]; R (B, 3, 3) tip orientation; Jp (B, 3, n) d p / d q;
            Jw (B, 3, n) angular velocity Jacobian (rad/s per joint unit); the last two None when
            ``with_jacobian`` is False.
        """
        q = np.asarray(q, dtype=float)
        b, n = q.shape
        s = (np.sin(q) * self._rev)[..., None, None]
        c = ((1.0 - np.cos(q)) * self._rev)[..., None, None]
        motion = np.zeros((b, n, 4, 4))
        motion[..., :3, :3] = np.eye(3) + s * self._k1 + c * self._k2
        motion[..., :3, 3] = (q * self._pri)[..., None] * self._axes
        motion[..., 3, 3] = 1.0
        local = self._origins @ motion  # (B, n, 4, 4)
        frames = np.empty_like(local)
        f = local[:, 0]
        frames[:, 0] = f
        for i in range(1, n):
            f = f @ local[:, i]
            frames[:, i] = f
        tip = f @ self._tip_offset
        p = tip[:, :3, 3]
        rot = tip[:, :3, :3]
        if not with_jacobian:
            return p, rot, None, None
        w = np.einsum("bnij,nj->bni", frames[..., :3, :3], self._axes)  # (B, n, 3)
        lin = np.where(
            self.revolute_mask[:, None], cross(w, p[:, None, :] - frames[..., :3, 3]), w
        )
        jp = lin.transpose(0, 2, 1)
        jw = (w * self._rev[:, None]).transpose(0, 2, 1)
        return p, rot, jp, jw

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Tip positions [m], shape (..., 3), of chain joints ``q`` (..., n) (numpy chain)."""
        q = np.asarray(q, dtype=float)
        flat = q.reshape(-1, self.n)
        p, _, _, _ = self.fk_jacobian(flat, with_jacobian=False)
        return p.reshape(*q.shape[:-1], 3)

    def tool_pitch(
        self,
        q: np.ndarray,
        axis: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0),
        direction: tuple[float, float, float] | np.ndarray = (0.0, 0.0, -1.0),
    ) -> np.ndarray:
        """Tool pitch [rad], shape (B,): the angle between the tool axis and ``direction``.

        ``q`` (B, n) chain joints; ``axis`` the tool axis in the tip frame (the syringe: +z);
        ``direction`` in the base frame (default straight down, so 0 = syringe vertical).
        """
        _, rot = self.fk_pose(q)
        a = rot @ np.asarray(axis, dtype=float)
        cosang = a @ np.asarray(direction, dtype=float)
        return np.arccos(np.clip(cosang, -1.0, 1.0))

    def fk_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (B, 3) [m] and rotation (B, 3, 3) of chain joints ``q`` (B, n)."""
        p, rot, _, _ = self.fk_jacobian(np.atleast_2d(q), with_jacobian=False)
        return p, rot

    # ------------------------------------------------------------------ pytorch-kinematics

    def pk_chain(self) -> Any:
        """The whole robot as a pytorch-kinematics ``Chain`` (float64, CPU), built once."""
        if self._pk_chain is None:
            import pytorch_kinematics as pk
            import torch

            self._pk_chain = pk.build_chain_from_urdf(self.urdf_text.encode("utf-8")).to(
                dtype=torch.float64
            )
        return self._pk_chain

    def pk_serial_chain(self, device: str = "cpu", dtype: Any = None) -> Any:
        """The base-to-tip chain as a pytorch-kinematics ``SerialChain`` on ``device``."""
        import pytorch_kinematics as pk
        import torch

        dtype = dtype or torch.float64
        key = (str(device), str(dtype))
        if self._pk_serial is None or self._pk_key != key:
            self._pk_serial = pk.build_serial_chain_from_urdf(
                self.urdf_text.encode("utf-8"), self.tip_link, self.base_link
            ).to(dtype=dtype, device=device)
            self._pk_key = key
        return self._pk_serial

    def fk_torch(self, q: torch.Tensor) -> torch.Tensor:
        """Batched tip positions with pytorch-kinematics.

        Args:
            q: chain joints, shape (B, n), on any device; float32 or float64.

        Returns:
            tip positions [m], shape (B, 3), same device and dtype.
        """
        chain = self.pk_serial_chain(device=str(q.device), dtype=q.dtype)
        tf = chain.forward_kinematics(q, end_only=True)
        return tf.get_matrix()[:, :3, 3]

    def link_poses(
        self, joints: np.ndarray, links: list[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Poses of named links (default all) in the base frame for full joint vectors.

        Args:
            joints: full joint vector(s), shape (N,) or (B, N), in :attr:`joint_names` order.
            links: link names; an unknown name is a :class:`KinematicsError`.

        Returns:
            link name -> 4x4 homogeneous matrices, shape (4, 4) or (B, 4, 4).
        """
        import torch

        chain = self.pk_chain()
        known = chain.get_link_names()
        wanted = list(known) if not links else list(links)
        unknown = [name for name in wanted if name not in known]
        if unknown:
            raise KinematicsError(
                f"no link named {unknown[0]!r}", details={"links": sorted(known)}
            )
        q = np.asarray(joints, dtype=float)
        single = q.ndim == 1
        q2 = np.atleast_2d(q)
        if q2.shape[-1] != len(self.joints):
            raise KinematicsError(
                f"expected {len(self.joints)} joints {self.joint_names}, got {q2.shape[-1]}"
            )
        tfs = chain.forward_kinematics(torch.as_tensor(q2, dtype=torch.float64))
        out = {}
        base_inv = None
        if self.base_link != self.root_link:
            base_inv = torch.linalg.inv(tfs[self.base_link].get_matrix())
        for name in wanted:
            m = tfs[name].get_matrix()
            if base_inv is not None:
                m = base_inv @ m
            arr = m.cpu().numpy()
            out[name] = arr[0] if single else arr
        return out
