"""vision/segment and vision/info.

`vision/segment` takes the image as raw encoded bytes in the payload and a `SegmentRequest` as JSON
in the attachment. The reply is a `SegmentReply` as JSON; when `return_mask` is set, the reply
payload is the mask PNG and the `SegmentReply` travels in the attachment.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from colonypick.schemas.common import (
    MAX_AREA_PX,
    MAX_COLONIES,
    MAX_IMAGE_SIDE_PX,
    MAX_PIXEL_COORD,
    MAX_TEXT_LEN,
    PART_CONFIG,
    Message,
    PixelPoint,
    Text,
)

PickStrategy = Literal["inscribed", "centroid"]
ColourClass = Literal["white", "blue", "yellow", "red", "brown", "other"]
"""The named class of a colony's mean colour (docs/architecture.md, Selection)."""
DishMode = Literal["required", "auto", "off"]


class SegmentRequest(Message):
    """Find the colonies in one image and choose a pick point in each."""

    strategy: PickStrategy = Field(
        default="inscribed",
        description="`inscribed`: the point deepest inside the mask (safe for non-convex "
        "colonies); "
        "`centroid`: the mask centroid (the paper's).",
    )
    min_area_px: float = Field(
        default=12.0, ge=0, le=MAX_AREA_PX,
        description="Smallest pickable colony [px^2].",
    )
    max_area_px: float | None = Field(
        default=None, ge=0, le=MAX_AREA_PX,
        description="Largest pickable colony [px^2]; None = no limit."
    )
    min_circularity: float = Field(
        default=0.55, ge=0, le=1, description="4*pi*area/perimeter^2 below which it is unpickable."
    )
    isolation_px: float = Field(
        default=6.0,
        ge=0,
        le=MAX_IMAGE_SIDE_PX,
        description="A colony whose edge is closer than this to another colony's edge is "
        "unpickable "
        "[px] (the syringe could touch the neighbour).",
    )
    min_pick_score: float = Field(
        default=0.8,
        ge=0,
        le=1,
        description="A colony whose mean mask probability (its score) is below this is found "
        "but not picked: the model is unsure it is a colony (marker writing, a reflection).",
    )
    threshold: float = Field(default=0.5, gt=0, lt=1, description="Mask probability threshold.")
    return_mask: bool = Field(
        default=False, description="Also return the instance mask PNG as the reply payload."
    )
    dish_mode: DishMode = Field(
        default="required",
        description="`required`: a frame without a Petri dish is an `invalid_request` error "
        "(details.reason = no_dish); `auto`: use the dish when found, else the whole image; "
        "`off`: the whole image (close-up tiles).",
    )


class Dish(BaseModel):
    """The dish found in the image (everything outside is ignored)."""

    model_config = PART_CONFIG

    center: PixelPoint = Field(description="Dish centre [px].")
    radius_px: float = Field(
        ge=0, le=MAX_PIXEL_COORD, description="Radius of the usable agar region [px]."
    )


class ColonyFeatures(BaseModel):
    """What a lab selects a colony by, in pixels and colour; millimetres come from the camera."""

    model_config = PART_CONFIG

    diameter_px: float = Field(
        ge=0, le=MAX_IMAGE_SIDE_PX * 2, description="Equivalent diameter, 2*sqrt(area/pi) [px]."
    )
    gap_px: float | None = Field(
        default=None, ge=0, le=MAX_PIXEL_COORD * 2,
        description="Gap from its edge to the nearest other colony's edge [px]; None = alone.",
    )
    rim_px: float | None = Field(
        default=None, ge=0, le=MAX_PIXEL_COORD * 2,
        description="Gap from its edge to the dish's edge [px]; None = no dish found.",
    )
    hue_deg: float = Field(ge=0, le=360, description="HSV hue of the mean colour [deg].")
    lightness: float = Field(ge=0, le=100, description="CIE L* of the mean colour (0-100).")
    a_star: float = Field(ge=-200, le=200, description="CIE a* of the mean colour.")
    b_star: float = Field(ge=-200, le=200, description="CIE b* of the mean colour.")
    chroma: float = Field(ge=0, le=300, description="CIE chroma sqrt(a*^2 + b*^2).")
    colour: ColourClass = Field(description="Named class of the mean colour.")


class Colony(BaseModel):
    """One colony instance found in the image."""

    model_config = PART_CONFIG

    id: int = Field(ge=1, le=MAX_COLONIES, description="Instance label in the mask (1..N).")
    centroid: PixelPoint = Field(description="Mask centroid [px].")
    pick: PixelPoint = Field(description="Chosen pick point [px] by the request's strategy.")
    area_px: float = Field(ge=0, le=MAX_AREA_PX, description="Mask area [px^2].")
    bbox: tuple[int, int, int, int] = Field(description="Bounding box (x, y, width, height) [px].")
    circularity: float = Field(description="4*pi*area/perimeter^2 (1 for a disc).")
    mean_rgb: tuple[float, float, float] = Field(description="Mean colour inside the mask (0-255).")
    score: float = Field(description="Mean mask probability inside the colony (0-1).")
    inscribed_radius_px: float = Field(
        description="Distance from the pick point to the colony edge [px]."
    )
    nearest_neighbour_px: float | None = Field(
        default=None, description="Edge-to-edge distance to the nearest other colony [px]."
    )
    pickable: bool = Field(description="Passes every filter of the request.")
    reject_reason: str | None = Field(
        default=None, max_length=MAX_TEXT_LEN,
        description="Why it is not pickable (area_small, area_large, circularity, "
        "isolation, edge, low_score)."
    )
    features: ColonyFeatures | None = Field(
        default=None, description="Size, gaps and colour for a selection (docs/architecture.md, "
        "Selection)."
    )


class SegmentTiming(BaseModel):
    """Where the time of one segmentation went [ms]."""

    model_config = PART_CONFIG

    decode_ms: float = Field(description="Image decode [ms].")
    model_ms: float = Field(description="Pre-processing and network [ms].")
    post_ms: float = Field(description="Instances, pick points and filters [ms].")
    total_ms: float = Field(description="End to end inside the service [ms].")


class SegmentReply(Message):
    """Colonies found in one image."""

    width: int = Field(gt=0, le=MAX_IMAGE_SIDE_PX, description="Width of the input image [px].")
    height: int = Field(gt=0, le=MAX_IMAGE_SIDE_PX, description="Height of the input image [px].")
    dish: Dish | None = Field(default=None, description="The dish region, if one was found.")
    colonies: list[Colony] = Field(
        max_length=MAX_COLONIES, description="Every colony found (pickable or not)."
    )
    n_pickable: int = Field(
        ge=0, le=MAX_COLONIES, description="How many colonies pass the filters."
    )
    model: Text = Field(description="Name of the model that produced the mask.")
    timing: SegmentTiming = Field(description="Latency breakdown.")
    mask_encoding: Literal["image/png"] | None = Field(
        default=None,
        description="Set when the reply payload carries the instance mask PNG (uint16 labels).",
    )
