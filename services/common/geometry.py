"""Pinhole camera geometry with OpenCV lens distortion (the sim camera and the orchestrator).

Frames (docs/architecture.md, Frames): `base` is the arm's URDF root, `camera` is the OpenCV
optical frame (z out of the lens, x right, y down), `image` is pixels with the origin at the
top-left corner. Poses are 4x4 homogeneous matrices `a_T_b` that map coordinates in frame b to
frame a. Everything is in metres and radians; pixels are pixels.

Only numpy and cv2 are used; cv2 is imported lazily so that importing this module stays cheap.

Example:
    >>> import numpy as np
    >>> cam = PinholeCamera.from_fov(640, 480, hfov_rad=1.0)
    >>> base_T_cam = look_at(eye=(0.0, 0.0, 0.3), target=(0.0, 0.0, 0.0))
    >>> uv = cam.project(np.array([[0.0, 0.0, 0.0]]), base_T_cam)
    >>> bool(np.allclose(uv, [[cam.cx, cam.cy]]))
    True
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N802, N803, N806

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from colonypick.schemas.camera import CameraIntrinsics

FloatArray = NDArray[np.float64]


class GeometryError(ValueError):
    """A geometric query without a valid answer (ray parallel to the plane, point behind camera)."""


JOINT_LIMIT_TOLERANCE = 1e-4
"""Default slack on joint limits for rounding [rad or m] (the arm's joint map uses the same)."""


LimitCode = Literal["invalid_request", "out_of_limits"]
"""The typed error codes (`schemas.common.ErrorCode`) a joint-limit check answers."""


class JointLimitError(ValueError):
    """A joint value outside what the arm allows; ``code`` is the typed error code.

    ``invalid_request`` for an unknown joint or a value that is not a finite number,
    ``out_of_limits`` for a value outside the joint's limits; ``details`` names the joint, the
    value and the limits.
    """

    def __init__(self, code: LimitCode, message: str, details: dict[str, Any] | None = None
                 ) -> None:
        super().__init__(message)
        self.code: LimitCode = code
        self.message = message
        self.details = details or {}


def check_joint_limits(
    joints: Mapping[str, float],
    limits: Mapping[str, tuple[float, float]],
    tolerance: float = JOINT_LIMIT_TOLERANCE,
) -> None:
    """Refuse `joints` unless every one is known, finite and within its (lower, upper) limits.

    One check for every service that takes joint values (`arm/move` against the joint map's
    limits, `ik/fk` against the URDF's): nothing is partially accepted, the first offending joint
    raises `JointLimitError` (see there for the codes and details).

    Args:
        joints: joint values [rad or m] by URDF joint name.
        limits: (lower, upper) [rad or m] of every known joint, in the order to list them.
        tolerance: slack on both limits for rounding [rad or m].
    """
    for name, q in joints.items():
        lim = limits.get(name)
        if lim is None:
            known = list(limits)
            raise JointLimitError(
                "invalid_request",
                f"unknown joint {name!r}; this arm has {', '.join(known)}",
                {"joint": name, "known": known},
            )
        if not math.isfinite(q):
            raise JointLimitError("invalid_request", f"joint {name!r} is {q}", {"joint": name})
        lo, hi = lim
        if q < lo - tolerance or q > hi + tolerance:
            raise JointLimitError(
                "out_of_limits",
                f"joint {name!r} = {q:.6g} outside its limits [{lo:.4f}, {hi:.4f}]",
                {"joint": name, "value": q, "lower": lo, "upper": hi},
            )


def _as_points(points: ArrayLike, dim: int) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"expected points of shape (N, {dim}), got {arr.shape}")
    return arr


def check_pose(T: ArrayLike) -> FloatArray:
    """Validate a 4x4 rigid transform and return it as float64.

    Args:
        T: (4, 4) homogeneous matrix with an orthonormal rotation block.

    Raises:
        ValueError: if the shape is wrong, an entry is not finite or the rotation is not a rotation.
    """
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"a pose must be a 4x4 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError("a pose must contain only finite numbers")
    R = M[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError("the rotation block of a pose must be orthonormal with det +1")
    return M


def invert_pose(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform `a_T_b` -> `b_T_a`.

    Args:
        T: (4, 4) rigid transform.
    """
    M = np.asarray(T, dtype=np.float64)
    R = M[:3, :3]
    t = M[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T: ArrayLike, points: ArrayLike) -> FloatArray:
    """Apply a 4x4 transform to points.

    Args:
        T: (4, 4) transform `a_T_b`.
        points: (N, 3) points in frame b [m].

    Returns:
        (N, 3) points in frame a [m].
    """
    M = np.asarray(T, dtype=np.float64)
    P = _as_points(points, 3)
    return P @ M[:3, :3].T + M[:3, 3]


def rot_x(a: float) -> FloatArray:
    """Rotation matrix (3, 3) about x by `a` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> FloatArray:
    """Rotation matrix (3, 3) about y by `a` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> FloatArray:
    """Rotation matrix (3, 3) about z by `a` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_pose(R: ArrayLike | None = None, t: ArrayLike | None = None) -> FloatArray:
    """A 4x4 pose from a (3, 3) rotation and a (3,) translation [m] (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def rotvec_to_matrix(rotvec: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) from an axis-angle vector (3,) [rad] (Rodrigues)."""
    r = np.asarray(rotvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


def matrix_to_rotvec(R: ArrayLike) -> FloatArray:
    """Axis-angle vector (3,) [rad] of a rotation matrix (3, 3)."""
    M = np.asarray(R, dtype=np.float64)
    cos_t = float(np.clip((np.trace(M) - 1.0) / 2.0, -1.0, 1.0))
    theta = math.acos(cos_t)
    if theta < 1e-12:
        return np.zeros(3)
    if math.pi - theta < 1e-6:
        # Near 180 degrees the antisymmetric part vanishes; take the axis from R + I.
        B = (M + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        i = int(np.argmax(axis))
        axis = B[:, i] / math.sqrt(max(B[i, i], 1e-12))
        return axis / np.linalg.norm(axis) * theta
    w = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return w / (2.0 * math.sin(theta)) * theta


def look_at(
    eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, -1.0, 0.0), roll_rad: float = 0.0
) -> FloatArray:
    """Pose `base_T_camera` of an OpenCV optical frame at `eye` looking at `target`.

    Image "up" (the camera's -y axis) points along `up` projected on the image plane; `roll_rad`
    then turns the camera about its optical axis.

    Args:
        eye: (3,) camera centre in base [m].
        target: (3,) point the optical axis passes through [m].
        up: (3,) direction that should appear up in the image.
        roll_rad: extra rotation about the optical axis [rad].

    Raises:
        GeometryError: if eye == target or `up` is parallel to the viewing direction.
    """
    e = np.asarray(eye, dtype=np.float64).reshape(3)
    z = np.asarray(target, dtype=np.float64).reshape(3) - e
    n = float(np.linalg.norm(z))
    if n < 1e-12:
        raise GeometryError("eye and target coincide")
    z /= n
    u = np.asarray(up, dtype=np.float64).reshape(3)
    y = -(u - np.dot(u, z) * z)
    ny = float(np.linalg.norm(y))
    if ny < 1e-9:
        raise GeometryError("`up` is parallel to the viewing direction")
    y /= ny
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1) @ rot_z(roll_rad)
    return make_pose(R, e)


@dataclass
class PinholeCamera:
    """Pinhole intrinsics with OpenCV distortion (k1, k2, p1, p2, k3) for one image size.

    Attributes:
        width, height: image size [px].
        fx, fy: focal lengths [px]; cx, cy: principal point [px].
        dist: distortion coefficients, 4, 5 or 8 of them in OpenCV order.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    _undist_cache: NDArray[np.float32] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError("image size must be positive")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("focal lengths must be positive")
        self.dist = tuple(float(d) for d in self.dist)
        if len(self.dist) not in (4, 5, 8):
            raise ValueError("dist must have 4, 5 or 8 coefficients")

    # construction ---------------------------------------------------------------------------
    @classmethod
    def from_intrinsics(cls, intr: CameraIntrinsics) -> PinholeCamera:
        """Build from the wire model `colonypick.schemas.camera.CameraIntrinsics`."""
        return cls(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, tuple(intr.dist))

    def to_intrinsics(self, rms_px: float | None = None) -> CameraIntrinsics:
        """The wire model `colonypick.schemas.camera.CameraIntrinsics` of this camera."""
        from colonypick.schemas.camera import CameraIntrinsics

        return CameraIntrinsics(
            width=self.width,
            height=self.height,
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            dist=list(self.dist),
            rms_px=rms_px,
        )

    @classmethod
    def from_fov(
        cls, width: int, height: int, hfov_rad: float, dist: Sequence[float] = (0.0,) * 5
    ) -> PinholeCamera:
        """A camera with square pixels, centred principal point and horizontal field of view."""
        f = (width / 2.0) / math.tan(hfov_rad / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, tuple(dist))

    @property
    def K(self) -> FloatArray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> FloatArray:
        """Distortion coefficients as a float64 vector."""
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return any(abs(d) > 0.0 for d in self.dist)

    # distortion ---------------------------------------------------------------------------
    def distort_normalized(self, xy: ArrayLike) -> FloatArray:
        """Apply the distortion model to normalised image coordinates.

        Args:
            xy: (N, 2) undistorted normalised coordinates (x/z, y/z).

        Returns:
            (N, 2) distorted normalised coordinates.
        """
        p = _as_points(xy, 2)
        d = list(self.dist) + [0.0] * (8 - len(self.dist))
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        x, y = p[:, 0], p[:, 1]
        r2 = x * x + y * y
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, uv: ArrayLike, iterations: int = 12) -> FloatArray:
        """Pixels -> undistorted normalised coordinates (x/z, y/z).

        Inverts the distortion by Newton's method (numerical 2x2 Jacobian per point), which
        converges to machine precision for any distortion a real lens calibration gives.

        Args:
            uv: (N, 2) distorted pixel coordinates.
            iterations: Newton iterations.

        Returns:
            (N, 2) normalised coordinates of the ray through each pixel.
        """
        p = _as_points(uv, 2)
        xd = np.stack([(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy], axis=1)
        if not self.has_distortion:
            return xd
        x = xd.copy()
        eps = 1e-7
        ex = np.array([[eps, 0.0]])
        ey = np.array([[0.0, eps]])
        for _ in range(iterations):
            r = self.distort_normalized(x) - xd
            jx = (self.distort_normalized(x + ex) - self.distort_normalized(x - ex)) / (2 * eps)
            jy = (self.distort_normalized(x + ey) - self.distort_normalized(x - ey)) / (2 * eps)
            a, c = jx[:, 0], jx[:, 1]
            b, d = jy[:, 0], jy[:, 1]
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            step = np.stack(
                [(d * r[:, 0] - b * r[:, 1]) / det, (a * r[:, 1] - c * r[:, 0]) / det], 1
            )
            x = x - step
            if float(np.max(np.abs(step))) < 1e-14:
                break
        return x

    def undistorted_grid(self, step_px: int = 8) -> NDArray[np.float32]:
        """Undistorted normalised coordinates of every pixel centre, (H, W, 2) float32, cached.

        With distortion the inverse is solved exactly on a grid every `step_px` pixels and
        interpolated bilinearly in between (distortion is smooth: the interpolation error is far
        below a thousandth of a pixel for real lenses), which keeps a new camera cheap.
        """
        if self._undist_cache is not None:
            return self._undist_cache
        W, H = self.width, self.height
        if not self.has_distortion:
            u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            g = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy], axis=-1)
            self._undist_cache = g.astype(np.float32)
            return self._undist_cache
        import cv2

        nu = (W - 1) // step_px + 2
        nv = (H - 1) // step_px + 2
        cu, cv_ = np.meshgrid(
            np.arange(nu, dtype=np.float64) * step_px, np.arange(nv, dtype=np.float64) * step_px
        )
        coarse = self.undistort_normalized(np.stack([cu.ravel(), cv_.ravel()], axis=1))
        coarse32 = coarse.reshape(nv, nu, 2).astype(np.float32)
        mu, mv = np.meshgrid(
            np.arange(W, dtype=np.float32) / step_px, np.arange(H, dtype=np.float32) / step_px
        )
        g32 = cv2.remap(coarse32, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        self._undist_cache = np.asarray(g32, dtype=np.float32)
        return self._undist_cache

    # projection ---------------------------------------------------------------------------
    def project_camera(self, points_cam: ArrayLike) -> FloatArray:
        """Project points given in the camera frame to (distorted) pixels.

        Args:
            points_cam: (N, 3) points in the OpenCV optical frame [m], z > 0.

        Returns:
            (N, 2) pixel coordinates (u, v). Points with z <= 0 give NaN.
        """
        P = _as_points(points_cam, 3)
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.stack([P[:, 0] / z, P[:, 1] / z], axis=1)
        xy[z <= 0] = np.nan
        xyd = self.distort_normalized(xy)
        return np.stack([self.fx * xyd[:, 0] + self.cx, self.fy * xyd[:, 1] + self.cy], axis=1)

    def project(self, points_base: ArrayLike, base_T_camera: ArrayLike) -> FloatArray:
        """Project base-frame points to pixels.

        Args:
            points_base: (N, 3) points in `base` [m].
            base_T_camera: (4, 4) pose of the optical frame in base.

        Returns:
            (N, 2) pixel coordinates; NaN for points behind the camera.
        """
        cam_T_base = invert_pose(base_T_camera)
        return self.project_camera(transform_points(cam_T_base, points_base))

    def rays(self, uv: ArrayLike, base_T_camera: ArrayLike | None = None) -> FloatArray:
        """Unit ray directions through pixels (distortion removed).

        Args:
            uv: (N, 2) pixel coordinates.
            base_T_camera: (4, 4) camera pose; None gives directions in the camera frame.

        Returns:
            (N, 3) unit directions, in base when a pose is given.
        """
        xy = self.undistort_normalized(uv)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        if base_T_camera is not None:
            d = d @ np.asarray(base_T_camera, dtype=np.float64)[:3, :3].T
        return d

    def backproject_to_plane(
        self,
        uv: ArrayLike,
        base_T_camera: ArrayLike,
        plane_point: ArrayLike = (0.0, 0.0, 0.0),
        plane_normal: ArrayLike = (0.0, 0.0, 1.0),
    ) -> FloatArray:
        """Intersect the rays through pixels with a plane, in base.

        Args:
            uv: (N, 2) pixel coordinates (distorted, as in the photo).
            base_T_camera: (4, 4) camera pose in base.
            plane_point: (3,) any point of the plane in base [m] (the agar: (0, 0, h)).
            plane_normal: (3,) plane normal in base.

        Returns:
            (N, 3) points on the plane in base [m].

        Raises:
            GeometryError: if a ray is parallel to the plane or hits it behind the camera.
        """
        T = np.asarray(base_T_camera, dtype=np.float64)
        d = self.rays(uv, T)
        o = T[:3, 3]
        pts, ok = intersect_plane(o, d, plane_point, plane_normal)
        if not np.all(ok):
            bad = np.flatnonzero(~ok).tolist()
            raise GeometryError(f"rays of pixels {bad} do not hit the plane in front of the camera")
        return pts

    def backproject_to_height(
        self, uv: ArrayLike, base_T_camera: ArrayLike, z_m: float
    ) -> FloatArray:
        """Intersect the rays through pixels with the horizontal plane z = `z_m` in base [m]."""
        return self.backproject_to_plane(uv, base_T_camera, (0.0, 0.0, z_m), (0.0, 0.0, 1.0))

    def plane_homography(self, base_T_camera: ArrayLike, base_T_plane: ArrayLike) -> FloatArray:
        """Homography (3, 3) from plane coordinates (x, y, 1) [m] to undistorted pixels.

        The plane is the z = 0 plane of the frame `base_T_plane`. Lens distortion is not a
        homography: use `plane_coordinates` for distorted images.
        """
        cam_T_plane = invert_pose(base_T_camera) @ np.asarray(base_T_plane, dtype=np.float64)
        M = np.stack([cam_T_plane[:3, 0], cam_T_plane[:3, 1], cam_T_plane[:3, 3]], axis=1)
        return self.K @ M

    def plane_coordinates(
        self, base_T_camera: ArrayLike, base_T_plane: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
        """Where every pixel's ray meets a plane, in that plane's own coordinates.

        The plane is z = 0 of `base_T_plane`. Used to render a textured plane with `cv2.remap`.

        Returns:
            x, y: (H, W) float32 plane coordinates [m] of each pixel centre; valid: (H, W) bool,
            False where the ray misses the plane or hits it behind the camera.
        """
        cam_T_plane = invert_pose(base_T_camera) @ np.asarray(base_T_plane, dtype=np.float64)
        plane_T_cam = invert_pose(cam_T_plane)
        g = self.undistorted_grid()
        R = plane_T_cam[:3, :3].astype(np.float32)
        o = plane_T_cam[:3, 3].astype(np.float32)
        # Ray direction (x, y, 1) in the camera frame, expressed in the plane frame.
        dx = R[0, 0] * g[..., 0] + R[0, 1] * g[..., 1] + R[0, 2]
        dy = R[1, 0] * g[..., 0] + R[1, 1] * g[..., 1] + R[1, 2]
        dz = R[2, 0] * g[..., 0] + R[2, 1] * g[..., 1] + R[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -o[2] / dz
        valid = np.isfinite(lam) & (lam > 0)
        lam = np.where(valid, lam, np.float32(0.0))
        x = (o[0] + lam * dx).astype(np.float32)
        y = (o[1] + lam * dy).astype(np.float32)
        return x, y, valid


def intersect_plane(
    origins: ArrayLike, directions: ArrayLike, plane_point: ArrayLike, plane_normal: ArrayLike
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Ray-plane intersection.

    Args:
        origins: (3,) or (N, 3) ray origins [m].
        directions: (N, 3) ray directions (any length).
        plane_point: (3,) point on the plane [m].
        plane_normal: (3,) its normal.

    Returns:
        points: (N, 3) intersections [m] (NaN where invalid); ok: (N,) True where the ray hits the
        plane at a positive distance.
    """
    d = _as_points(directions, 3)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    n = np.asarray(plane_normal, dtype=np.float64).reshape(3)
    p0 = np.asarray(plane_point, dtype=np.float64).reshape(3)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((p0 - o) @ n) / denom
    ok = np.isfinite(lam) & (np.abs(denom) > 1e-12) & (lam > 0)
    with np.errstate(invalid="ignore"):
        pts = o + np.where(ok, lam, 0.0)[:, None] * d
    pts[~ok] = np.nan
    return pts, ok


@dataclass
class HandEyeCorrection:
    """A small rigid correction of the camera pose found by calibration.

    The corrected pose is `base_T_camera @ camera_T_corrected`, where the correction is a rotation
    `rotvec_rad` (axis-angle) and a translation `offset_m`, both in the camera's optical frame.
    Measure it once with `estimate` from a known target at a known place, store it with `to_dict`
    and apply it to every FK camera pose with `apply`.
    """

    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rms_error_m: float | None = None

    def matrix(self) -> FloatArray:
        """The correction `camera_T_corrected` (4, 4)."""
        return make_pose(rotvec_to_matrix(self.rotvec_rad), self.offset_m)

    def apply(self, base_T_camera: ArrayLike) -> FloatArray:
        """Corrected camera pose (4, 4) from the FK pose (4, 4)."""
        return np.asarray(base_T_camera, dtype=np.float64) @ self.matrix()

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (metres, radians)."""
        return {
            "offset_m": list(self.offset_m),
            "rotvec_rad": list(self.rotvec_rad),
            "rms_error_m": self.rms_error_m,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HandEyeCorrection:
        """Inverse of `to_dict`."""
        return cls(
            offset_m=tuple(float(v) for v in d.get("offset_m", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
            rotvec_rad=tuple(float(v) for v in d.get("rotvec_rad", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
            rms_error_m=d.get("rms_error_m"),
        )

    @classmethod
    def estimate(
        cls,
        camera: PinholeCamera,
        base_T_camera: ArrayLike,
        points_base: ArrayLike,
        pixels: ArrayLike,
    ) -> HandEyeCorrection:
        """Find the correction from known points seen at measured pixels.

        Solves the camera pose from the correspondences (`cv2.solvePnP`, at least 4 points; 3 or
        fewer fall back to a pure translation in the plane of the points) and expresses it relative
        to the FK pose.

        Args:
            camera: the calibrated intrinsics.
            base_T_camera: (4, 4) camera pose from FK at the joints where the photo was taken.
            points_base: (N, 3) known target points in base [m].
            pixels: (N, 2) where they were seen in the photo [px].

        Returns:
            The correction, with `rms_error_m` = RMS distance on the targets' plane between the
            known points and the back-projected pixels after correction.
        """
        import cv2

        T = np.asarray(base_T_camera, dtype=np.float64)
        P = _as_points(points_base, 3)
        uv = _as_points(pixels, 2)
        if len(P) != len(uv) or len(P) < 1:
            raise ValueError("need as many pixels as points, at least one")
        z_mean = float(P[:, 2].mean())
        if len(P) >= 4:
            cam_T_base0 = invert_pose(T)
            rvec0, _ = cv2.Rodrigues(cam_T_base0[:3, :3])
            tvec0 = cam_T_base0[:3, 3].reshape(3, 1)
            ok, rvec, tvec = cv2.solvePnP(
                P, uv, camera.K, camera.D, rvec0.copy(), tvec0.copy(), True, cv2.SOLVEPNP_ITERATIVE
            )
            if not ok:
                raise GeometryError("solvePnP failed on the hand-eye points")
            R, _ = cv2.Rodrigues(rvec)
            base_T_cam_true = invert_pose(make_pose(R, tvec.ravel()))
            C = invert_pose(T) @ base_T_cam_true
            corr = cls(
                offset_m=tuple(float(v) for v in C[:3, 3]),  # type: ignore[arg-type]
                rotvec_rad=tuple(float(v) for v in matrix_to_rotvec(C[:3, :3])),  # type: ignore[arg-type]
            )
        else:
            seen = camera.backproject_to_height(uv, T, z_mean)
            delta_base = (P - seen).mean(axis=0)
            corr = cls(offset_m=tuple(float(v) for v in T[:3, :3].T @ delta_base))  # type: ignore[arg-type]
        seen_c = camera.backproject_to_height(uv, corr.apply(T), z_mean)
        corr.rms_error_m = float(np.sqrt(np.mean(np.sum((seen_c - P) ** 2, axis=1))))
        return corr
