"""Wire models of the LLMI3D API (DESIGN sections 3-5): what clients send and receive.

Pydantic only: this module imports neither torch, FastAPI nor ``model``, so the SDK
(``pip install 'llmi3d[client]'``) uses the server's own request and response models. Requests
are strict about shape (unknown fields are a 422) and numbers (finite, positive focal lengths,
non-degenerate boxes, no booleans or strings where a number belongs). Checks that need the image
size or the model (principal point, prompt inside the image, a usable ground plane) are the
server's: ``service/request_geometry.py``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

DEFAULT_FOV_DEG = 60.0

# strict: JSON numbers only (an int is fine), never true/false or "1.5"
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Positive = Annotated[float, Field(strict=True, gt=0, allow_inf_nan=False)]
IncludeField = Literal["corners_2d", "corners_3d"]

# A 1x1 transparent PNG keeps the examples short and valid.
_EXAMPLE_IMAGE = (
    "data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNkYPhfDwAChw"
    "GA60e6kgAAAABJRU5ErkJggg=="
)


class Camera(BaseModel):
    """Intrinsics of the image as uploaded: ``fx, fy, cx, cy``, or ``K``, or ``fov_deg``
    (none: the default FOV), and optionally the ground plane the objects stand on."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"fx": 721.5377, "fy": 721.5377, "cx": 609.5593, "cy": 172.854},
                {"K": [[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]]},
                {"fov_deg": 60},
                {"fov_deg": 80, "ground_plane": [0, -1, 0, 1.65]},
            ]
        },
    )

    fx: Positive | None = None
    fy: Positive | None = None
    cx: Finite | None = None
    cy: Finite | None = None
    K: (
        tuple[
            tuple[Finite, Finite, Finite],
            tuple[Finite, Finite, Finite],
            tuple[Finite, Finite, Finite],
        ]
        | None
    ) = None
    fov_deg: Annotated[float, Field(strict=True, gt=0, lt=180, allow_inf_nan=False)] | None = None
    ground_plane: tuple[Finite, Finite, Finite, Finite] | None = Field(
        None,
        description="a X + b Y + c Z + d = 0 in the camera frame (metres), e.g. [0, -1, 0, 1.65] "
        "for a level camera 1.65 m above the ground: boxes are moved along their rays to rest "
        "on it (objects that clearly do not stand on it keep the model's depth)",
    )

    @model_validator(mode="after")
    def _one_form(self) -> Camera:
        pinhole = (self.fx, self.fy, self.cx, self.cy)
        forms = [any(v is not None for v in pinhole), self.K is not None, self.fov_deg is not None]
        if sum(forms) > 1 or (sum(forms) == 0 and self.ground_plane is None):
            raise ValueError(
                "give exactly one of: fx/fy/cx/cy, K, fov_deg (or none, beside a ground_plane)"
            )
        if forms[0] and any(v is None for v in pinhole):
            raise ValueError("fx, fy, cx and cy must all be given")
        if self.K is not None:
            (fx, _, _), (k10, fy, _), bottom = self.K
            if not (fx > 0 and fy > 0):
                raise ValueError(f"K focal lengths must be positive, got fx={fx}, fy={fy}")
            if k10 != 0 or tuple(bottom) != (0, 0, 1):
                raise ValueError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        return self


class Prompt(BaseModel):
    """A caption (or a VQA question), optionally with a 2D box or point in image pixels."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"text": "the white car on the left"},
                {"text": "this car", "box_2d": [387.6, 181.5, 423.8, 203.1]},
                {"text": "the car here", "point_2d": [405.0, 192.0]},
            ]
        },
    )

    text: str = Field(min_length=1)
    box_2d: tuple[Finite, Finite, Finite, Finite] | None = None  # x1, y1, x2, y2
    point_2d: tuple[Finite, Finite] | None = None  # x, y

    @model_validator(mode="after")
    def _check(self) -> Prompt:
        if not self.text.strip():
            raise ValueError("text must not be blank")
        if self.box_2d is not None:
            x1, y1, x2, y2 = self.box_2d
            if not (x2 > x1 and y2 > y1):
                raise ValueError(f"box_2d needs x1 < x2 and y1 < y2, got {list(self.box_2d)}")
        if self.box_2d is not None and self.point_2d is not None:
            raise ValueError("give box_2d or point_2d, not both")
        return self


class GroundParams(BaseModel):
    """Everything of a grounding request but the image (the multipart ``request`` part)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "camera": {"fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9},
                    "prompt": {"text": "the white car on the left"},
                    "task": "ground",
                    "include": ["corners_2d", "corners_3d"],
                }
            ]
        },
    )

    camera: Camera | None = None  # None: 60 deg horizontal FOV, centred principal point
    prompt: Prompt
    task: Literal["ground", "vqa"] = "ground"
    include: list[IncludeField] = Field(default_factory=list, max_length=2)


class GroundRequest(GroundParams):
    """The JSON body of ``POST /ground``: the image as a base64 data URL plus the parameters."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "image": _EXAMPLE_IMAGE,
                    "camera": {"fov_deg": 60},
                    "prompt": {"text": "the white car on the left"},
                    "include": ["corners_2d"],
                }
            ]
        },
    )

    image: str = Field(min_length=1)


# --------------------------------------------------------------------------------------------
# Responses
# --------------------------------------------------------------------------------------------


class Size3D(BaseModel):
    length: float  # along the object's local x
    width: float  # along local z
    height: float  # along local y


class Rotation(BaseModel):
    matrix: tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]
    ]
    quaternion_wxyz: tuple[float, float, float, float]


class Box3D(BaseModel):
    center: tuple[float, float, float]  # (X, Y, Z) camera frame, metres
    size: Size3D
    rotation: Rotation


class Detection(BaseModel):
    label: str
    center_2d: tuple[float, float]  # projection of the box centre, pixels
    depth: float  # Z, metres
    box_3d: Box3D
    bbox_2d: tuple[float, float, float, float] | None  # clipped extent; None: box behind camera
    corners_3d: list[tuple[float, float, float]] | None = None  # 8, order v0..v7
    corners_2d: list[tuple[float, float] | None] | None = None  # None where not projectable
    corners_in_front: list[bool] | None = None
    # What set the box: "model" (the heads' geometry projection), "box_fit" (the translation
    # fitted to the prompt box), "region" (yaw and size read from the prompted region),
    # "ground_plane" (the request's plane), "ground_pitch_estimated" (beside it: the plane's
    # pitch refitted from the image's ground-standing objects, its height held),
    # "ground_plane_estimated" (the plane estimated from the image's ground-standing objects or
    # its other box prompts, `CameraOut.ground_plane_source`), "detector" (the box fitted was
    # the 2D detector's for a caption or point), "point_region" (no detection held the point:
    # the box fitted was a region read around it at the category's prior size).
    depth_sources: list[str] = Field(default_factory=lambda: ["model"])

    @model_serializer(mode="wrap")
    def _drop_unrequested(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        for key in ("corners_3d", "corners_2d", "corners_in_front"):
            if data.get(key) is None:
                data.pop(key, None)
        return data


class ImageInfo(BaseModel):
    width: int
    height: int


class CameraOut(BaseModel):
    fx: float
    fy: float
    cx: float
    cy: float
    source: Literal["provided", "default_fov"]
    # the request's plane as n · X = d with n the unit normal towards the ground: [n, -d];
    # left out of the response when the request gave none
    ground_plane: tuple[float, float, float, float] | None = None
    # where that plane came from: "provided" (the request's), "estimated" (the camera's height
    # and pitch estimated from the ground-standing objects the 2D detector found, when the
    # request gave none: model/geometry/ground_plane.py); left out with the plane
    ground_plane_source: Literal["provided", "estimated"] | None = None

    @model_serializer(mode="wrap")
    def _drop_no_plane(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        if self.ground_plane is None:
            data.pop("ground_plane", None)
            data.pop("ground_plane_source", None)
        return data


class Timing(BaseModel):
    queue: float  # waiting for the worker
    preprocess: float  # decode + visual prompt + letterbox + tokenize
    model: float  # the batch's forward pass (shared by its items)
    total: float  # arrival to response


class Resolution(BaseModel):
    """How a caption's object was chosen among the candidates of its category (DESIGN §9)."""

    category: str | None = None  # the category the caption names (None: it names none)
    relation: str  # what singled it out, in words: "nearest", "2nd from the left", ...
    n_candidates: int  # how many of the category were found and grounded
    reason: str | None = None  # why nothing was chosen (then `detections` is empty)
    note: str | None = None  # how a tie or an unread colour was settled
    # The 2D box (x1, y1, x2, y2, image pixels) the chosen object's 3D box was fitted to: the
    # detector's, read again zoomed around it.
    box_2d: tuple[float, float, float, float] | None = None

    @model_serializer(mode="wrap")
    def _drop_none(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        return {k: v for k, v in handler(self).items() if v is not None or k == "category"}


class GroundResponse(BaseModel):
    id: str
    model: str
    image: ImageInfo
    camera: CameraOut
    answer: str | None  # the VQA answer; None for task "ground"
    # A caption resolved among candidates: the chosen one first, then the rest of its category.
    detections: list[Detection]
    timing_ms: Timing
    batch_size: int  # how many requests shared this one's forward pass
    # For a caption the 2D detector found candidates for: how the first detection was chosen,
    # or why there is none. Left out of other responses.
    resolution: Resolution | None = None

    @model_serializer(mode="wrap")
    def _drop_no_resolution(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        if self.resolution is None:
            data.pop("resolution", None)
        return data


class ProblemItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    errors: list[ProblemItem] | None = None
    request_id: str
