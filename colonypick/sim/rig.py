"""An imperfect rig: the errors of real hobby hardware, drawn from a seed, for the simulated world.

The software only ever knows the rig's nominal model (the URDF, the joint map, the camera's
intrinsics and mount, the station file's plate centre and agar height) plus what calibration
learned. The simulated world uses the true one, built here from a `RigErrors`:

- **servos** (`ServoPlant`): the firmware's pulse width gives the angle the horn is told to go
  to; the horn reaches it through a direction-dependent deadband (backlash, the gear train's
  play: the output stays put until the input has moved half the band past it), then with a gain
  error about the servo's centre (90 deg) and a zero offset. The joint map turns the true servo
  angle into the true joint angle as it does for the nominal one;
- **links** (`true_urdf`): each joint's origin moved by a few tenths of a millimetre to a
  millimetre, the camera's mount moved and turned (`camera_joint`);
- **camera** (`true_camera`): the focal length scaled, the principal point moved, the radial
  distortion changed;
- **plate** (`true_scene`): the dish (and every colony on it) moved in the table plane, the agar
  surface higher or lower than the station file says.

`draw_rig("realistic", seed)` draws each error from a uniform spread (`REALISTIC`); `ideal` is
the exact rig of before. A `RigErrors` is YAML (`save_rig`, `load_rig`), so a run names the rig it
ran on. What the world did is kept as truth rows (`TruthRow`, one JSON line each, `append_truth`
and `read_truth`): the arm simulation writes the true and the believed joints at every syringe
stroke, and the scoring reads them (docs/architecture.md, The imperfect rig).
"""

# R, T, K follow the maths and OpenCV.
# ruff: noqa: N806

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from colonypick.services.common.geometry import PinholeCamera

Profile = Literal["ideal", "realistic", "custom"]
Vec3 = tuple[float, float, float]

#: The reference arm's servo joints, in channel order (robots/reference_arm.urdf).
SERVO_JOINTS = ("base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch")
#: The URDF joints whose origin a link-length error moves (the links between the servos and the
#: needle's tip).
LINK_JOINTS = ("shoulder_pitch", "elbow_pitch", "wrist_pitch", "syringe_tip_joint")
#: The fixed joint that carries the camera on the arm.
CAMERA_JOINT = "camera_joint"
#: The servo's centre [deg], about which a gain error turns.
SERVO_CENTRE_DEG = 90.0


@dataclass(frozen=True)
class Spread:
    """Half-widths of the uniform spreads `draw_rig` draws from (the issue's realistic profile)."""

    zero_deg: float = 3.0
    gain: float = 0.02
    backlash_deg: tuple[float, float] = (0.6, 1.4)  # a range, not a half-width
    link_mm: float = 1.0
    focal: float = 0.03
    principal_px: float = 10.0
    k1: float = 0.05
    mount_mm: float = 2.0
    mount_deg: float = 1.0
    plate_mm: float = 2.0
    agar_mm: float = 0.5


REALISTIC = Spread()


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class JointError(_Model):
    """One servo's errors."""

    zero_deg: float = Field(default=0.0, description="Zero offset of the horn [deg].")
    gain: float = Field(default=0.0, description="Relative gain error about 90 deg (0.02 = 2 %).")
    backlash_deg: float = Field(
        default=0.0, ge=0.0, description="Full width of the deadband [deg]."
    )


class CameraError(_Model):
    """The camera's errors against its nominal intrinsics and mount."""

    focal_scale: float = Field(default=0.0, description="Relative focal length error (0.03 = 3 %).")
    principal_px: tuple[float, float] = Field(
        default=(0.0, 0.0), description="Principal point shift [px]."
    )
    k1: float = Field(default=0.0, description="Added radial distortion k1.")
    mount_mm: Vec3 = Field(
        default=(0.0, 0.0, 0.0), description="Mount offset in its parent link [mm]."
    )
    mount_deg: Vec3 = Field(
        default=(0.0, 0.0, 0.0), description="Mount rotation (roll, pitch, yaw) [deg]."
    )


class RigErrors(_Model):
    """Every error of one rig; all zero is the ideal rig."""

    profile: Profile = Field(default="ideal", description="How it was made.")
    seed: int | None = Field(default=None, description="The seed it was drawn from.")
    joints: dict[str, JointError] = Field(default_factory=dict, description="Per servo joint.")
    links_mm: dict[str, Vec3] = Field(
        default_factory=dict, description="Offset of each URDF joint's origin [mm]."
    )
    camera: CameraError = Field(default_factory=CameraError, description="The camera.")
    plate_mm: tuple[float, float] = Field(
        default=(0.0, 0.0), description="Dish offset in base x, y [mm]."
    )
    agar_mm: float = Field(
        default=0.0, description="Agar surface above the station file's height [mm]."
    )

    @property
    def ideal(self) -> bool:
        """No error at all."""
        zero = RigErrors(profile=self.profile, seed=self.seed)
        return (
            self.model_dump(exclude={"joints", "links_mm"})
            == zero.model_dump(exclude={"joints", "links_mm"})
            and all(e == JointError() for e in self.joints.values())
            and all(v == (0.0, 0.0, 0.0) for v in self.links_mm.values())
        )

    def joint(self, name: str) -> JointError:
        """The errors of servo joint `name` (none when the rig names none)."""
        return self.joints.get(name, JointError())


def draw_rig(
    profile: Profile = "realistic", seed: int = 0, spread: Spread = REALISTIC
) -> RigErrors:
    """A rig of `profile`: `ideal` (no error) or `realistic` (errors drawn from `spread`)."""
    if profile == "ideal":
        return RigErrors(profile="ideal", seed=seed)
    if profile != "realistic":
        raise ValueError(f"unknown rig profile {profile!r}: ideal or realistic")
    rng = np.random.default_rng(seed)

    def u(half: float, n: int | None = None) -> float | tuple[float, ...]:
        v = rng.uniform(-half, half, n)
        return float(v) if n is None else tuple(float(x) for x in v)

    joints = {
        name: JointError(
            zero_deg=u(spread.zero_deg),
            gain=u(spread.gain),
            backlash_deg=float(rng.uniform(*spread.backlash_deg)),
        )
        for name in SERVO_JOINTS
    }
    links = {name: u(spread.link_mm, 3) for name in LINK_JOINTS}
    cam = CameraError(
        focal_scale=u(spread.focal),
        principal_px=u(spread.principal_px, 2),
        k1=u(spread.k1),
        mount_mm=u(spread.mount_mm, 3),
        mount_deg=u(spread.mount_deg, 3),
    )
    return RigErrors(
        profile="realistic",
        seed=seed,
        joints=joints,
        links_mm=links,
        camera=cam,
        plate_mm=u(spread.plate_mm, 2),
        agar_mm=u(spread.agar_mm),
    )


def save_rig(rig: RigErrors, path: str | Path) -> None:
    """Write `rig` as YAML."""
    Path(path).write_text(yaml.safe_dump(rig.model_dump(mode="json"), sort_keys=False))


def load_rig(path: str | Path) -> RigErrors:
    """Read a rig written by `save_rig` (or by hand)."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    return RigErrors.model_validate(data)


# servos -----------------------------------------------------------------------------------------
class ServoPlant:
    """The servos between the firmware's pulses and the joints, for one rig.

    `command(joint, servo_deg)` is fed every commanded servo angle (from the pulse width) in the
    order the firmware emits them; `servo_deg(joint)` is where the horn really is. The deadband is
    a play of `backlash_deg`: the gear train's output lags its input by up to half of it, on the
    side it came from. A joint never commanded reads None.
    """

    def __init__(self, rig: RigErrors) -> None:
        self.rig = rig
        self._out: dict[str, float] = {}

    def command(self, joint: str, servo_deg: float) -> None:
        """The firmware told `joint`'s servo to go to `servo_deg` [deg]."""
        half = self.rig.joint(joint).backlash_deg / 2
        out = self._out.get(joint)
        if out is None:
            out = servo_deg  # switched on: the horn starts where it is told
        out = min(max(out, servo_deg - half), servo_deg + half)
        self._out[joint] = out

    def servo_deg(self, joint: str) -> float | None:
        """Where `joint`'s horn is [deg], with its gain and zero errors."""
        out = self._out.get(joint)
        if out is None:
            return None
        e = self.rig.joint(joint)
        return SERVO_CENTRE_DEG + (out - SERVO_CENTRE_DEG) * (1.0 + e.gain) + e.zero_deg

    def reset(self) -> None:
        """Power cycled: the next command starts each horn afresh."""
        self._out.clear()


def pulse_to_deg(us: float, min_us: float = 500.0, max_us: float = 2500.0) -> float:
    """The servo angle [deg] a pulse width commands (firmware/src/channels.h's linear map)."""
    return (us - min_us) / (max_us - min_us) * 180.0


# geometry ---------------------------------------------------------------------------------------
def _floats(text: str | None) -> list[float]:
    return [float(v) for v in (text or "0 0 0").split()]


def true_urdf(nominal: str, rig: RigErrors) -> str:
    """The URDF text of the true arm.

    Joint origins are moved by `links_mm`, the camera's mount by the camera's `mount_mm` and
    `mount_deg`. Joints the text lacks are ignored.
    """
    root = ET.fromstring(nominal)
    for j in root.iter("joint"):
        name = j.get("name", "")
        d_mm: tuple[float, ...] | None = rig.links_mm.get(name)
        d_rpy: tuple[float, ...] = (0.0, 0.0, 0.0)
        if name == CAMERA_JOINT:
            d_mm = tuple(a + b for a, b in zip(d_mm or (0, 0, 0), rig.camera.mount_mm, strict=True))
            d_rpy = tuple(math.radians(v) for v in rig.camera.mount_deg)
        if d_mm is None and d_rpy == (0.0, 0.0, 0.0):
            continue
        origin = j.find("origin")
        if origin is None:
            origin = ET.SubElement(j, "origin")
        off = d_mm or (0.0, 0.0, 0.0)
        xyz = [v + d / 1000.0 for v, d in zip(_floats(origin.get("xyz")), off, strict=True)]
        rpy = [v + d for v, d in zip(_floats(origin.get("rpy")), d_rpy, strict=True)]
        origin.set("xyz", " ".join(f"{v:.9g}" for v in xyz))
        origin.set("rpy", " ".join(f"{v:.9g}" for v in rpy))
    return ET.tostring(root, encoding="unicode")


def true_camera(nominal: PinholeCamera, rig: RigErrors) -> PinholeCamera:
    """The true pinhole model of the camera whose nominal one is `nominal`."""
    c = rig.camera
    dist = list(nominal.dist)
    dist[0] += c.k1
    return PinholeCamera(
        nominal.width,
        nominal.height,
        nominal.fx * (1.0 + c.focal_scale),
        nominal.fy * (1.0 + c.focal_scale),
        nominal.cx + c.principal_px[0],
        nominal.cy + c.principal_px[1],
        tuple(dist),
    )


def true_scene(scene: object, rig: RigErrors) -> object:
    """The scene as the world has it: dish and colonies moved by `plate_mm`, agar by `agar_mm`.

    `scene` is a `colonypick.sim.scene.Scene` (typed loosely: that module imports this one). The
    nominal scene is what the station file is written from; the destination is left where it is.
    """
    dx, dy = (v / 1000.0 for v in rig.plate_mm)
    plate = scene.plate.model_copy(  # type: ignore[attr-defined]
        update={
            "center_m": (scene.plate.center_m[0] + dx, scene.plate.center_m[1] + dy),  # type: ignore[attr-defined]
            "agar_z_m": scene.plate.agar_z_m + rig.agar_mm / 1000.0,  # type: ignore[attr-defined]
        }
    )
    colonies = [
        c.model_copy(update={"x_m": c.x_m + dx, "y_m": c.y_m + dy})
        for c in scene.colonies  # type: ignore[attr-defined]
    ]
    return scene.model_copy(update={"plate": plate, "colonies": colonies})  # type: ignore[attr-defined]


class Kinematics:
    """Forward kinematics of one URDF text (the true arm's, for the world), with yourdfpy."""

    def __init__(self, urdf_text: str) -> None:
        import io

        import yourdfpy

        self.urdf = yourdfpy.URDF.load(
            io.StringIO(urdf_text), build_scene_graph=True, load_meshes=False,
            build_collision_scene_graph=False, load_collision_meshes=False,
        )  # fmt: skip
        self._names = set(self.urdf.actuated_joint_names)

    def pose(self, joints: dict[str, float], link: str) -> NDArray[np.float64]:
        """base_T_link (4, 4) at `joints` (names the URDF lacks are ignored, missing ones at 0)."""
        self.urdf.update_cfg({k: float(v) for k, v in joints.items() if k in self._names})
        T = self.urdf.get_transform(link, self.urdf.base_link)
        return np.asarray(T, dtype=np.float64)

    def point(self, joints: dict[str, float], link: str = "syringe_tip") -> NDArray[np.float64]:
        """The origin of `link` in base [m] (3,)."""
        return self.pose(joints, link)[:3, 3].copy()



def true_kinematics(rig: RigErrors, urdf_text: str | None = None) -> Kinematics:
    """The world's FK for `rig`: `Kinematics` of `true_urdf` of `urdf_text`.

    `urdf_text` is the nominal arm (None: the shipped reference arm). The sim arm, the sim
    camera, the demo's scoring and the calibration all build the world this way.
    """
    if urdf_text is None:
        from colonypick.robots import urdf

        urdf_text = urdf("reference_arm").read_text(encoding="utf-8")
    return Kinematics(true_urdf(urdf_text, rig))

# truth rows -------------------------------------------------------------------------------------
class TruthRow(_Model):
    """What the world did at one syringe stroke: the true and the believed joints."""

    wall: float = Field(description="Unix time [s].")
    event: Literal["aspirate", "dispense", "move"] = Field(description="What happened.")
    believed: dict[str, float] = Field(description="The joints the firmware reports [rad, m].")
    true: dict[str, float] = Field(description="The joints the servos really reached [rad, m].")


def append_truth(path: str | Path, row: TruthRow) -> None:
    """Append `row` as one JSON line, flushed."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row.model_dump(mode="json")) + "\n")


def read_truth(path: str | Path) -> list[TruthRow]:
    """Every row of a truth file ([] when there is none); a torn last line is dropped."""
    p = Path(path)
    if not p.exists():
        return []
    rows = []
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(TruthRow.model_validate_json(line))
        except ValueError:
            continue
    return rows


# the world's state on the bus (sim only) --------------------------------------------------------
def truth_key(station: str) -> str:
    """The key the simulated arm publishes `SimTruth` on: `colonypick/<station>/sim/truth`.

    Only the simulated world (the sim camera, the demo's scoring, tests) reads it; no service's
    decision may (the software knows only its nominal model and calibration).
    """
    return f"colonypick/{station}/sim/truth"


class SimTruth(_Model):
    """The true state of the simulated arm, published with every `arm/state` (sim only)."""

    stamp: float = Field(description="Unix time [s].")
    joints: dict[str, float] = Field(description="True joints, from the pulses [rad, m].")
    believed: dict[str, float] = Field(description="The joints the firmware reports [rad, m].")
    tip: Vec3 | None = Field(default=None, description="True needle tip in base [m].")
    touches: list[Vec3] = Field(
        default_factory=list,
        description="True tip in base [m] at every aspirate since the simulated arm started.",
    )


# the second look (sim and hardware alike: it reads only two frames) -----------------------------
def find_touch(
    before: NDArray[np.uint8],
    after: NDArray[np.uint8],
    box: tuple[int, int, int, int],
    min_change: float = 42.0,
    min_px: int = 2,
    margin_px: int = 24,
    max_shift_px: int = 10,
) -> tuple[float, float] | None:
    """Where a needle touched the colony in `box`, from a frame before and one after; None: not.

    The two frames (RGB uint8, same size, taken from about the same pose) are aligned on the box
    and `margin_px` around it (the shift of least squared difference, up to `max_shift_px`,
    subpixel), so an arm that came back a few pixels off does not read as a change. A touch is a
    compact patch inside the box, at least `min_px` pixels, whose colour moved by `min_change` or
    more (RGB distance, 0-255 levels) from every pixel of `before` within one pixel of it, so an
    edge sampled a little elsewhere does not count: the dent a needle leaves
    (`colonypick.sim.plate.TouchMark`: a dark pit, the colony's material taken away around it),
    not the faint dimple of a needle that met bare agar.

    Args:
        before: (H, W, 3) uint8 RGB frame of the first look.
        after: the same of the second look.
        box: the colony's pixel box (x0, y0, x1, y1) in `before`, x1 and y1 exclusive.
        min_change: how far a touched pixel's colour moved [RGB levels].
        min_px: how many connected pixels a touch covers at least.
        margin_px: context around the box used for the alignment [px].
        max_shift_px: the largest shift between the looks that is aligned [px].

    Returns:
        The (u, v) pixel of `after` where the mark changed most, or None (not touched).

    Raises:
        ValueError: frames of different or non-RGB shape, or a box outside the frame or empty.
    """
    import cv2

    a = np.asarray(before)
    b = np.asarray(after)
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"before and after must be RGB frames of one size: {a.shape}, {b.shape}")
    h, w = a.shape[:2]
    x0, y0, x1, y1 = (int(v) for v in box)
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise ValueError(f"box {box} is empty or outside the {w}x{h} frame")
    X0, Y0 = max(0, x0 - margin_px), max(0, y0 - margin_px)
    X1, Y1 = min(w, x1 + margin_px), min(h, y1 + margin_px)
    ca = a[Y0:Y1, X0:X1].astype(np.float32)
    cb = b[Y0:Y1, X0:X1].astype(np.float32)
    reach = max(1, min(max_shift_px, (min(ca.shape[:2]) - 4) // 2))
    ga = np.asarray(cv2.cvtColor(ca, cv2.COLOR_RGB2GRAY), np.float32)
    sx, sy = _align(ga, np.asarray(cv2.cvtColor(cb, cv2.COLOR_RGB2GRAY), np.float32), reach)
    M = np.array([[1, 0, sx], [0, 1, sy]], np.float32)
    cb = np.asarray(
        cv2.warpAffine(cb, M, (cb.shape[1], cb.shape[0]), flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE),
        np.float32,
    )  # fmt: skip
    # the colour distance of each aligned pixel of `after` to the nearest of `before` within 1 px
    pad = np.pad(ca, ((1, 1), (1, 1), (0, 0)), mode="edge")
    hh, ww = ca.shape[:2]
    change = np.full((hh, ww), np.inf, np.float32)
    for dy in range(3):
        for dx in range(3):
            d = np.linalg.norm(cb - pad[dy : dy + hh, dx : dx + ww], axis=2)
            np.minimum(change, d, out=change)
    inner = np.zeros(change.shape, bool)
    inner[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0] = True
    hit = ((change >= min_change) & inner).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(hit, connectivity=8)
    best: tuple[float, float] | None = None
    most = -1.0
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < min_px:
            continue
        vals = np.where(lab == i, change, -np.inf)
        r, c = np.unravel_index(int(np.argmax(vals)), vals.shape)
        if float(vals[r, c]) > most:
            most = float(vals[r, c])
            best = (float(c + X0 - sx), float(r + Y0 - sy))
    return best


def _align(ga: NDArray[np.float32], gb: NDArray[np.float32], r: int) -> tuple[float, float]:
    """The shift (dx, dy) [px] that moves grey image `gb` onto `ga` (least squares, subpixel)."""
    h, w = ga.shape
    core = ga[r : h - r, r : w - r]
    ssd = np.empty((2 * r + 1, 2 * r + 1), np.float64)
    for j in range(2 * r + 1):
        for i in range(2 * r + 1):
            d = gb[j : j + h - 2 * r, i : i + w - 2 * r] - core
            ssd[j, i] = float(np.mean(d * d))
    jj, ii = np.unravel_index(int(np.argmin(ssd)), ssd.shape)
    j, i = int(jj), int(ii)

    def vertex(lo: float, mid: float, hi: float) -> float:
        den = lo - 2 * mid + hi
        return 0.0 if den <= 0 else float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))

    fx = vertex(ssd[j, i - 1], ssd[j, i], ssd[j, i + 1]) if 0 < i < 2 * r else 0.0
    fy = vertex(ssd[j - 1, i], ssd[j, i], ssd[j + 1, i]) if 0 < j < 2 * r else 0.0
    # gb[y + s] matches ga[y]: warping gb by -s puts it on ga
    return -(i - r + fx), -(j - r + fy)
