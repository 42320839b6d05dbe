"""The simulated world: a scene file (plate pose, agar, colonies, destination) and its rendering.

A scene lives in the arm's `base` frame (metres, radians; robots/README.md: x forward, y left,
z up, z = 0 the table). The plate frame has its origin at the dish centre on the agar surface, its
z up and its x turned by `plate.yaw_rad` from base x. Colonies are given in base (x, y); they sit on
the agar at `plate.agar_z_m`.

`load_scene` reads YAML, `random_scene` makes a realistic one from a seed (well-isolated colonies
and a few touching or merged groups that a picker must refuse), `SceneRenderer` draws what a
camera at a given pose sees, through `colonypick.services.common.geometry` and
`colonypick.sim.plate`.
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N802, N803, N806

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from colonypick.schemas.vision import ColourClass
from colonypick.services.common.geometry import PinholeCamera, make_pose, rot_z
from colonypick.sim.plate import (
    XGAL_BLUE,
    XGAL_BLUE_CENTRE,
    XGAL_WHITE,
    AgarSpec,
    ColonySpec,
    Photometric,
    PlateSpec,
    PlateTexture,
    TouchMark,
    photometric,
    render_texture,
    render_view,
    smooth_noise,
    with_touches,
)
from colonypick.sim.scoring import Footprint

logger = logging.getLogger(__name__)

SCENES_DIR = Path(__file__).resolve().parent / "scenes"
DEFAULT_SCENE = SCENES_DIR / "default.yaml"


def scene_path(name_or_path: str | None) -> str | None:
    """The file of a shipped scene by name (`default`, `blue-white`), else the path as given."""
    if name_or_path is None:
        return None
    shipped = SCENES_DIR / f"{name_or_path}.yaml"
    plain = "/" not in name_or_path and not name_or_path.endswith((".yaml", ".yml"))
    if plain and shipped.exists():
        return str(shipped)
    return name_or_path


def shipped_scenes() -> list[str]:
    """Names of the scenes shipped in `colonypick/sim/scenes/`."""
    return sorted(p.stem for p in SCENES_DIR.glob("*.yaml"))

Color = tuple[float, float, float]


class SceneError(ValueError):
    """A scene file that cannot be read or does not make sense."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _check_color(v: Color) -> Color:
    if not all(0.0 <= c <= 1.0 for c in v):
        raise ValueError("colours are RGB floats in [0, 1]")
    return v


class AgarModel(_Model):
    """The medium (see `colonypick.sim.plate.AgarSpec`)."""

    kind: Literal["lab", "homemade"] = Field(default="lab", description="Commercial or homemade.")
    color: Color = Field(default=(0.78, 0.68, 0.45), description="RGB in [0, 1] over white.")
    opacity: float = Field(default=0.92, ge=0.0, le=1.0, description="1 = opaque.")
    mottle: float = Field(default=0.02, ge=0.0, le=0.3, description="Unevenness of the pour.")
    grain: float = Field(default=0.008, ge=0.0, le=0.2, description="Fine texture amplitude.")
    rim_width_m: float = Field(default=1.5e-3, ge=0.0, description="Meniscus/clear rim width [m].")
    rim_clearing: float = Field(default=0.0, ge=0.0, le=1.0, description="Rim clarity (homemade).")

    _c = field_validator("color")(_check_color)


class PlateModel(_Model):
    """The source dish in base."""

    center_m: tuple[float, float] = Field(
        default=(0.180, 0.0), description="(x, y) of the dish centre in base [m]."
    )
    agar_z_m: float = Field(default=0.010, description="Height of the agar surface in base [m].")
    yaw_rad: float = Field(default=0.0, description="Turn of the plate frame about base z [rad].")
    dish_radius_m: float = Field(
        default=0.0435, gt=0.005, lt=0.2, description="Inner radius of the dish (the agar) [m]."
    )
    wall_m: float = Field(default=2.0e-3, gt=0, description="Dish wall thickness as seen [m].")
    lid_offset_m: tuple[float, float] = Field(
        default=(0.0004, -0.0003), description="Lid centre relative to the dish centre [m]."
    )
    agar: AgarModel = Field(default_factory=AgarModel, description="The medium.")
    marker: int = Field(default=1, ge=0, le=10, description="Handwritten labels on the lid.")
    condensation: float = Field(default=0.0, ge=0.0, le=1.0, description="Droplets on the lid.")
    light_dir_rad: float = Field(default=0.8, description="Azimuth of the light [rad].")
    seed: int = Field(default=0, description="Seed of the plate's textures.")


class ColonyModel(_Model):
    """One colony, positioned in base."""

    id: int = Field(ge=1, description="Scene id of the colony (unique).")
    x_m: float = Field(description="Centre x in base [m].")
    y_m: float = Field(description="Centre y in base [m].")
    radius_m: float = Field(gt=0, le=0.01, description="Mean radius [m].")
    shape: Literal["round", "irregular", "lobed"] = Field(default="round", description="Outline.")
    irregularity: float = Field(default=0.0, ge=0.0, le=0.6, description="Outline harmonics.")
    shape_seed: int = Field(default=0, description="Seed of the outline.")
    color: Color = Field(default=(0.94, 0.92, 0.85), description="RGB in [0, 1].")
    opacity: float = Field(default=0.95, ge=0.05, le=1.0, description="0 clear .. 1 opaque.")
    dome: float = Field(default=0.6, ge=0.0, le=1.0, description="Height of the dome (shading).")
    gloss: float = Field(default=0.4, ge=0.0, le=1.0, description="Specular highlight strength.")
    center_color: Color | None = Field(
        default=None, description="RGB in [0, 1] of a central spot (X-gal's darker blue centre)."
    )
    colour: ColourClass | None = Field(
        default=None,
        description="The colour class a lab would name it by (the truth a `--select` on colour "
        "is scored against); None = the class of `color` (`select.colour_class`).",
    )

    _c = field_validator("color")(_check_color)

    def colour_name(self) -> str:
        """Its colour class: `colour`, else the class of its body colour `color`."""
        if self.colour is not None:
            return self.colour
        import cv2

        from colonypick.services.common.select import colour_class

        rgb = np.asarray(self.color, np.float32).reshape(1, 1, 3)
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).reshape(3)
        return colour_class(float(lab[0]), float(lab[1]), float(lab[2]))


class DestinationModel(_Model):
    """Where picked colonies go: spots on a second dish or the wells of a 96-well plate."""

    kind: Literal["dish", "well_plate_96"] = Field(default="dish", description="Layout name.")
    center_m: tuple[float, float] = Field(
        default=(0.090, 0.1559),
        description="(x, y) of the dish centre or plate centre in base [m].",
    )
    z_m: float = Field(default=0.010, description="Height of the surface the tip dispenses on [m].")
    pitch_m: float = Field(default=0.009, gt=0, description="Slot spacing [m] (96-well: 9 mm).")
    radius_m: float = Field(
        default=0.036, gt=0, description="Dish: slots are the grid points within this radius [m]."
    )
    yaw_rad: float = Field(default=0.0, description="Turn of the slot grid about z [rad].")

    def slots(self) -> list[tuple[float, float, float]]:
        """Every slot (x, y, z) in base [m], in fill order (rows, then columns)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        pts: list[tuple[float, float]] = []
        if self.kind == "well_plate_96":
            for r in range(8):
                for k in range(12):
                    pts.append(((r - 3.5) * self.pitch_m, (k - 5.5) * self.pitch_m))
        else:
            n = int(self.radius_m // self.pitch_m)
            for r in range(-n, n + 1):
                for k in range(-n, n + 1):
                    x, y = r * self.pitch_m, k * self.pitch_m
                    if math.hypot(x, y) <= self.radius_m:
                        pts.append((x, y))
        cx, cy = self.center_m
        return [(cx + c * x - s * y, cy + s * x + c * y, self.z_m) for x, y in pts]


class SimCameraModel(_Model):
    """How the simulated camera looks (its intrinsics and what lies around the dish)."""

    width: int = Field(default=640, gt=0, description="Image width [px].")
    height: int = Field(default=480, gt=0, description="Image height [px].")
    vfov_rad: float = Field(
        default=math.radians(45.0), gt=0.1, lt=3.0, description="Vertical field of view [rad]."
    )
    dist: list[float] = Field(
        default_factory=lambda: [-0.08, 0.01, 0.0, 0.0, 0.0],
        description="OpenCV distortion (k1, k2, p1, p2, k3) of the simulated lens.",
    )
    bench_color: Color = Field(default=(0.12, 0.12, 0.13), description="Table colour RGB [0, 1].")
    noise_sigma: float = Field(default=0.01, ge=0.0, le=0.2, description="Sensor noise.")
    blur_sigma_px: float = Field(default=0.5, ge=0.0, le=5.0, description="Optical blur [px].")
    px_per_m: float = Field(default=9000.0, gt=500, description="Plate texture resolution [px/m].")

    def camera(self) -> PinholeCamera:
        """The pinhole model of this camera."""
        f = (self.height / 2.0) / math.tan(self.vfov_rad / 2.0)
        return PinholeCamera(
            self.width,
            self.height,
            f,
            f,
            (self.width - 1) / 2,
            (self.height - 1) / 2,
            tuple(self.dist),
        )


class Scene(_Model):
    """A whole simulated world for one station."""

    name: str = Field(default="scene", description="Name for reports.")
    plate: PlateModel = Field(default_factory=PlateModel, description="The source dish.")
    colonies: list[ColonyModel] = Field(default_factory=list, description="Colonies in base.")
    destination: DestinationModel = Field(
        default_factory=DestinationModel, description="Where samples are dispensed."
    )
    camera: SimCameraModel = Field(
        default_factory=SimCameraModel, description="The simulated camera."
    )

    @model_validator(mode="after")
    def _check(self) -> Scene:
        ids = [c.id for c in self.colonies]
        if len(set(ids)) != len(ids):
            raise ValueError("colony ids must be unique")
        cx, cy = self.plate.center_m
        for c in self.colonies:
            if math.hypot(c.x_m - cx, c.y_m - cy) + c.radius_m > self.plate.dish_radius_m:
                raise ValueError(f"colony {c.id} lies outside the dish")
        return self

    # frames ---------------------------------------------------------------------------------
    def base_T_plate(self) -> NDArray[np.float64]:
        """Pose (4, 4) of the plate frame (dish centre on the agar, z up) in base."""
        cx, cy = self.plate.center_m
        return make_pose(rot_z(self.plate.yaw_rad), (cx, cy, self.plate.agar_z_m))

    def to_plate(self, xy_base: NDArray[np.float64]) -> NDArray[np.float64]:
        """Base (x, y) points (N, 2) [m] -> plate-frame (x, y) [m]."""
        p = np.asarray(xy_base, dtype=np.float64).reshape(-1, 2) - np.asarray(self.plate.center_m)
        c, s = math.cos(self.plate.yaw_rad), math.sin(self.plate.yaw_rad)
        return np.c_[c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]]

    def to_base(self, xy_plate: NDArray[np.float64]) -> NDArray[np.float64]:
        """Plate-frame (x, y) points (N, 2) [m] -> base (x, y) [m]."""
        p = np.asarray(xy_plate, dtype=np.float64).reshape(-1, 2)
        c, s = math.cos(self.plate.yaw_rad), math.sin(self.plate.yaw_rad)
        return np.c_[c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]] + np.asarray(
            self.plate.center_m
        )

    # colonies -------------------------------------------------------------------------------
    def colony_spec(self, c: ColonyModel) -> ColonySpec:
        """The renderer's description of colony `c`, in the plate frame."""
        x, y = self.to_plate(np.array([[c.x_m, c.y_m]]))[0]
        return ColonySpec(
            x_m=float(x),
            y_m=float(y),
            radius_m=c.radius_m,
            shape=c.shape,
            irregularity=c.irregularity,
            shape_seed=c.shape_seed,
            color=c.color,
            opacity=c.opacity,
            edge_color=None,
            center_color=c.center_color,
            dome=c.dome,
            gloss=c.gloss,
        )

    def plate_spec(self) -> PlateSpec:
        """The renderer's description of the plate (colonies in scene order, label = index + 1)."""
        p = self.plate
        return PlateSpec(
            dish_radius_m=p.dish_radius_m,
            wall_m=p.wall_m,
            lid_offset_m=p.lid_offset_m,
            agar=AgarSpec(**p.agar.model_dump()),
            colonies=[self.colony_spec(c) for c in self.colonies],
            marker=p.marker,
            condensation=p.condensation,
            light_dir_rad=p.light_dir_rad,
            seed=p.seed,
        )

    def outline_base(self, c: ColonyModel, n: int = 180) -> NDArray[np.float64]:
        """Outline polygon (n, 2) of a colony in base (x, y) [m]."""
        return self.to_base(self.colony_spec(c).outline(n))

    def footprints(self, n: int = 180) -> list[Footprint]:
        """Every colony's footprint in base, for pick scoring (`colonypick.sim.scoring`)."""
        return [
            Footprint(
                colony_id=c.id,
                center=(c.x_m, c.y_m),
                z=self.plate.agar_z_m,
                radius_m=c.radius_m,
                outline=self.outline_base(c, n),
            )
            for c in self.colonies
        ]

    def gaps_m(self) -> dict[int, float]:
        """For each colony id, the edge-to-edge distance to its nearest neighbour [m] (inf alone).

        Uses the outlines, so touching or merged colonies have a gap of 0 or less.
        """
        specs = {c.id: self.colony_spec(c) for c in self.colonies}
        polys = {i: s.outline(90) for i, s in specs.items()}
        out: dict[int, float] = {}
        for i, si in specs.items():
            best = math.inf
            for j, sj in specs.items():
                if i == j:
                    continue
                centre_d = math.hypot(si.x_m - sj.x_m, si.y_m - sj.y_m)
                if centre_d - si.max_radius_m() - sj.max_radius_m() > best:
                    continue
                if sj.contains(polys[i]).any() or si.contains(polys[j]).any():
                    best = min(best, 0.0)
                    continue
                d = float(sj.distance(polys[i], n=180).min())
                best = min(best, d)
            out[i] = best
        return out

    def isolated(self, min_gap_m: float) -> list[int]:
        """Ids of colonies whose nearest neighbour is at least `min_gap_m` away, edge to edge."""
        return [i for i, g in self.gaps_m().items() if g >= min_gap_m]

    def colony_at(self, x_m: float, y_m: float) -> ColonyModel | None:
        """The colony whose outline contains base point (x, y), if any (topmost)."""
        p = self.to_plate(np.array([[x_m, y_m]]))
        for c in reversed(self.colonies):
            if self.colony_spec(c).contains(p)[0]:
                return c
        return None


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------
def load_scene(path: str | Path | None = None) -> Scene:
    """Read a scene YAML file (None = the default scene shipped with the package).

    Raises:
        SceneError: if the file is missing, not YAML, or not a valid scene.
    """
    p = Path(path) if path is not None else DEFAULT_SCENE
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise SceneError(f"cannot read scene {p}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise SceneError(f"scene {p} is not valid YAML: {exc}") from exc
    try:
        return Scene.model_validate(data or {})
    except ValueError as exc:
        raise SceneError(f"invalid scene {p}: {exc}") from exc


def save_scene(scene: Scene, path: str | Path) -> None:
    """Write a scene as YAML (round-trips with `load_scene`)."""
    data = scene.model_dump(mode="json")
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def random_scene(
    seed: int,
    n_isolated: int = 12,
    n_groups: int = 3,
    plate: PlateModel | None = None,
    min_gap_m: float = 3.0e-3,
) -> Scene:
    """A realistic random scene.

    `n_isolated` colonies (1.0-2.5 mm radius, round or slightly irregular, one or two lobed)
    placed at least `min_gap_m` apart edge to edge from everything, plus `n_groups` groups of 2-3
    touching or merged colonies that a picker should refuse, all inside the dish.

    Args:
        seed: the same seed gives the same scene.
        n_isolated: well-separated colonies.
        n_groups: touching/merged groups.
        plate: the dish (default: the reference arm's layout, lab agar).
        min_gap_m: edge gap kept around isolated colonies [m].
    """
    rng = np.random.default_rng(seed)
    pl = plate or PlateModel(seed=int(rng.integers(0, 2**31 - 1)))
    R = pl.dish_radius_m * 0.85
    body = [(0.97, 0.96, 0.92), (0.95, 0.92, 0.8), (0.97, 0.94, 0.84)][int(rng.integers(0, 3))]
    placed: list[tuple[float, float, float]] = []  # plate frame x, y, max radius
    out: list[dict[str, Any]] = []  # colony fields, plus the plate-frame centre "x", "y"

    def free(x: float, y: float, r: float, gap: float) -> bool:
        if math.hypot(x, y) + r > R:
            return False
        return all(math.hypot(x - px, y - py) >= r + pr + gap for px, py, pr in placed)

    def colour() -> Color:
        c = np.clip(np.asarray(body) + rng.normal(0, 0.015, 3), 0, 1)
        return (float(c[0]), float(c[1]), float(c[2]))

    def add(x: float, y: float, r: float, shape: str, irr: float) -> None:
        out.append(
            {
                "x": x,
                "y": y,
                "radius_m": r,
                "shape": shape,
                "irregularity": irr,
                "shape_seed": int(rng.integers(0, 2**31 - 1)),
                "color": colour(),
                "opacity": float(rng.uniform(0.88, 0.98)),
                "dome": float(rng.uniform(0.4, 0.8)),
                "gloss": float(rng.uniform(0.2, 0.6)),
            }
        )

    # touching and merged groups first (they need room)
    for _ in range(n_groups):
        for _try in range(200):
            gx, gy = rng.uniform(-R, R, 2)
            r0 = float(rng.uniform(1.2e-3, 2.0e-3))
            if free(gx, gy, 3.2 * r0, min_gap_m):
                break
        else:
            continue
        k = int(rng.integers(2, 4))
        ang = rng.uniform(0, 2 * math.pi)
        members = []
        for j in range(k):
            r = float(r0 * rng.uniform(0.75, 1.1))
            # centre distance below the sum of radii: merged; about equal: touching
            d = (r0 + r) * float(rng.uniform(0.7, 0.98)) if j else 0.0
            a = ang + j * rng.uniform(1.6, 2.4)
            members.append((gx + d * math.cos(a), gy + d * math.sin(a), r))
        for x, y, r in members:
            add(x, y, r, "round", 0.0)
        placed.append((gx, gy, 3.2 * r0))
    # isolated colonies
    for i in range(n_isolated):
        for _try in range(400):
            r = float(rng.uniform(1.2e-3, 2.8e-3))
            shape, irr = ("round", 0.0)
            if i % 5 == 3:
                shape, irr = "lobed", float(rng.uniform(0.2, 0.3))
            elif i % 4 == 1:
                shape, irr = "irregular", float(rng.uniform(0.05, 0.1))
            rmax = r * (1.45 if shape != "round" else 1.05)
            x, y = (float(v) for v in rng.uniform(-R, R, 2))
            if free(x, y, rmax, min_gap_m):
                placed.append((x, y, rmax))
                add(x, y, r, shape, irr)
                break
    # base frame, ids in drawing order
    c, s = math.cos(pl.yaw_rad), math.sin(pl.yaw_rad)
    cols = []
    for k, fields in enumerate(out, start=1):
        x, y = float(fields.pop("x")), float(fields.pop("y"))
        bx, by = pl.center_m[0] + c * x - s * y, pl.center_m[1] + s * x + c * y
        cols.append(ColonyModel(id=k, x_m=bx, y_m=by, **fields))
    return Scene(name=f"random-{seed}", plate=pl, colonies=cols)


def blue_white_scene(seed: int, blue_fraction: float = 0.5) -> Scene:
    """A blue/white screening plate: `random_scene(seed)`'s colonies coloured as on X-gal.

    About `blue_fraction` of the colonies are blue (lacZ intact: X-gal cleaved), with a darker
    centre, the rest white (the inserts a lab picks); each colony's `colour` says which.
    """
    base = random_scene(seed, n_isolated=16, n_groups=2)
    rng = np.random.default_rng(seed + 7)
    cols = []
    for c in base.colonies:
        blue = bool(rng.random() < blue_fraction)
        jitter = rng.normal(0, 0.015, 3)
        body = np.clip(np.asarray(XGAL_BLUE if blue else XGAL_WHITE) + jitter, 0, 1)
        cols.append(c.model_copy(update={
            "color": tuple(float(v) for v in body),
            "center_color": XGAL_BLUE_CENTRE if blue else None,
            "colour": "blue" if blue else "white",
        }))  # fmt: skip
    return base.model_copy(update={"name": "blue-white", "colonies": cols})


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------
AGAR_TOUCH_M = 0.1e-3
"""A tip this high above bare agar, or lower, touches it [m]."""


def colony_height_m(c: ColonyModel) -> float:
    """How high colony `c` stands above the agar [m] (0.2 mm flat .. 0.8 mm a full dome)."""
    return 0.2e-3 + 0.6e-3 * c.dome


class SceneRenderer:
    """Draws what a camera sees of a scene; the plate texture is rendered once and reused.

    Example:
        >>> r = SceneRenderer(load_scene())
        >>> rgb, labels = r.render(base_T_camera)            # doctest: +SKIP
    """

    def __init__(self, scene: Scene, camera: PinholeCamera | None = None) -> None:
        self.scene = scene
        self.camera = camera or scene.camera.camera()
        self._texture: PlateTexture | None = None
        self._background: NDArray[np.float32] | None = None
        self._marked: tuple[tuple[TouchMark, ...], PlateTexture] | None = None

    @property
    def texture(self) -> PlateTexture:
        """The plate texture (rendered on first use)."""
        if self._texture is None:
            self._texture = render_texture(self.scene.plate_spec(), self.scene.camera.px_per_m)
        return self._texture

    def background(self) -> NDArray[np.float32]:
        """(H, W, 3) float32 image of the bench around the dish."""
        if self._background is None:
            H, W = self.camera.height, self.camera.width
            rng = np.random.default_rng(self.scene.plate.seed + 1)
            bg = np.empty((H, W, 3), np.float32)
            bg[:] = np.asarray(self.scene.camera.bench_color, np.float32)
            bg *= (1.0 + 0.1 * smooth_noise(rng, (H, W), 3))[..., None]
            self._background = np.clip(bg, 0, 1)
        return self._background

    def touch_marks(self, touches: Sequence[Sequence[float]]) -> list[TouchMark]:
        """The marks the needle tips `touches` ((x, y, z) in base [m]) leave on this scene.

        A tip over a colony marks it (a dent) when it went down to the colony's top
        (`colony_height_m` above the agar) or lower; a tip over bare agar leaves a faint dimple
        when it went down to within `AGAR_TOUCH_M` of the surface; a tip higher, or off the
        agar, leaves nothing.
        """
        tex = self.texture
        h, w = tex.labels.shape
        marks: list[TouchMark] = []
        for t in touches:
            if len(t) != 3 or not all(math.isfinite(float(v)) for v in t):
                raise ValueError(f"a touch is a finite (x, y, z) in base [m], not {t!r}")
            x, y, z = (float(v) for v in t)
            px, py = self.scene.to_plate(np.array([[x, y]]))[0]
            col, row = (round(float(v)) for v in tex.to_pixels(np.float32(px), np.float32(py)))
            if not (0 <= row < h and 0 <= col < w):
                continue
            if math.hypot(px, py) > self.scene.plate.dish_radius_m:
                continue
            above = z - self.scene.plate.agar_z_m
            label = int(tex.labels[row, col])
            if label > 0:
                if above <= colony_height_m(self.scene.colonies[label - 1]):
                    marks.append(TouchMark(float(px), float(py), "colony", label))
            elif above <= AGAR_TOUCH_M:
                marks.append(TouchMark(float(px), float(py), "agar"))
        return marks

    def marked_texture(self, touches: Sequence[Sequence[float]] | None) -> PlateTexture:
        """The plate texture with the marks of `touches` drawn (the last one is kept)."""
        marks = tuple(self.touch_marks(touches or []))
        if not marks:
            return self.texture
        if self._marked is None or self._marked[0] != marks:
            self._marked = (marks, with_touches(self.texture, self.scene.plate_spec(), list(marks)))
        return self._marked[1]

    def render(
        self,
        base_T_camera: NDArray[np.float64],
        frame_seed: int = 0,
        touches: Sequence[Sequence[float]] | None = None,
    ) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
        """One frame from the camera pose.

        Args:
            base_T_camera: (4, 4) pose of the optical frame in base (from `ik/fk`).
            frame_seed: seed of this frame's sensor noise.
            touches: needle tips (x, y, z) in base [m] that went down on the plate (the true tip
                at every aspirate, `SimTruth.touches`): each leaves its mark (`touch_marks`).

        Returns:
            rgb: (H, W, 3) uint8; labels: (H, W) uint16, colony `scene.colonies[i]` = i + 1.
        """
        img, labels = render_view(
            self.marked_texture(touches),
            self.camera,
            base_T_camera,
            self.scene.base_T_plate(),
            self.background(),
        )
        cam = self.scene.camera
        params = Photometric(
            light_gradient=0.0,  # steady light: frames differ only by their sensor noise
            vignette=0.12,
            glare=0,
            blur_sigma_px=cam.blur_sigma_px,
            noise_sigma=cam.noise_sigma,
        )
        rgb = photometric(img, params, np.random.default_rng(frame_seed))
        return rgb, labels

    def label_ids(self, labels: NDArray[np.uint16]) -> dict[int, int]:
        """Map of label value -> scene colony id for the labels present in a rendered frame."""
        present = np.unique(labels)
        return {int(v): self.scene.colonies[int(v) - 1].id for v in present if v > 0}
