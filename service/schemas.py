"""Request and response models of ``POST /ground`` (DESIGN sections 3 and 4).

Requests are strict about shape (unknown fields are a 422) and about numbers (finite, positive
focal lengths, non-degenerate boxes). Checks that need the image size (principal point, prompt
inside the image) run after the header is read: ``resolve_camera`` and ``check_prompt_geometry``.
``detection_from_prediction`` turns a model ``Box3DPrediction`` into the response's detection
with ``model/geometry.py`` (corners, projections, clipped 2D box, quaternion).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import torch
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

from model import geometry
from model.ground import normalise_plane
from service.errors import ProblemError

if TYPE_CHECKING:
    from model.inference import Box3DPrediction

DEFAULT_FOV_DEG = 60.0
# A principal point may sit off-centre (crops), but not more than one image size outside it.
PRINCIPAL_POINT_MARGIN = 1.0
# Focal lengths outside [0.01, 1000] x the longer image side are FOVs of ~178 deg or ~0.06 deg:
# nonsense that only makes the back-projection overflow.
FOCAL_RANGE = (0.01, 1000.0)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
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
    fov_deg: Annotated[float, Field(gt=0, lt=180, allow_inf_nan=False)] | None = None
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
        if self.ground_plane is not None:
            normalise_plane(torch.tensor(self.ground_plane, dtype=torch.float64))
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
    # What set the depth: "model" (the heads' geometry projection), "box_fit" (the translation
    # fitted to the prompt box), "region" (yaw and size read from the prompted region),
    # "ground_plane" (the request's plane).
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

    @model_serializer(mode="wrap")
    def _drop_no_plane(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        if self.ground_plane is None:
            data.pop("ground_plane", None)
        return data


class Timing(BaseModel):
    queue: float  # waiting for the worker
    preprocess: float  # decode + visual prompt + letterbox + tokenize
    model: float  # the batch's forward pass (shared by its items)
    total: float  # arrival to response


class GroundResponse(BaseModel):
    id: str
    model: str
    image: ImageInfo
    camera: CameraOut
    answer: str | None  # the VQA answer; None for task "ground"
    detections: list[Detection]
    timing_ms: Timing
    batch_size: int  # how many requests shared this one's forward pass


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


# --------------------------------------------------------------------------------------------
# Checks that need the image size, and the prediction -> detection conversion
# --------------------------------------------------------------------------------------------


def _field_error(loc: list[str | int], msg: str) -> ProblemError:
    return ProblemError(
        422,
        detail=f"{'.'.join(map(str, loc))}: {msg}",
        errors=[{"loc": loc, "msg": msg, "type": "value_error"}],
    )


def resolve_camera(camera: Camera | None, width: int, height: int) -> tuple[np.ndarray, CameraOut]:
    """(3, 3) float64 K of the uploaded image and its echo; 422 for implausible intrinsics."""
    if camera is None or (camera.K is None and camera.fx is None):
        fov = DEFAULT_FOV_DEG if camera is None or camera.fov_deg is None else camera.fov_deg
        K = geometry.default_intrinsics(width, height, fov).numpy()  # (3, 3)
        given = camera is not None and camera.fov_deg is not None
        source: Literal["provided", "default_fov"] = "provided" if given else "default_fov"
    elif camera.K is not None:
        K = np.asarray(camera.K, dtype=np.float64)  # (3, 3)
        source = "provided"
    else:
        assert camera.fx and camera.fy and camera.cx is not None and camera.cy is not None
        K = np.array(
            [[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]]
        )  # (3, 3)
        source = "provided"
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    side = max(width, height)
    lo, hi = FOCAL_RANGE
    for name, f in (("fx", fx), ("fy", fy)):
        if not lo * side <= f <= hi * side:
            raise _field_error(
                ["body", "camera", name],
                f"focal length {f:g} px is implausible for a {width}x{height} image "
                f"(allowed {lo * side:g} to {hi * side:g})",
            )
    m = PRINCIPAL_POINT_MARGIN
    for name, c, extent in (("cx", cx, width), ("cy", cy, height)):
        if not -m * extent <= c <= (1 + m) * extent:
            raise _field_error(
                ["body", "camera", name],
                f"principal point {c:g} is far outside the image (0 to {extent})",
            )
    plane = None
    if camera is not None and camera.ground_plane is not None:
        normal, distance = normalise_plane(torch.tensor(camera.ground_plane, dtype=torch.float64))
        plane = (*(float(x) for x in normal), -float(distance))
    return K, CameraOut(fx=fx, fy=fy, cx=cx, cy=cy, source=source, ground_plane=plane)


def check_prompt_geometry(prompt: Prompt, width: int, height: int) -> None:
    """422 when the box or point prompt is not inside the ``width x height`` image."""
    if prompt.box_2d is not None:
        x1, y1, x2, y2 = prompt.box_2d
        if not (x1 >= 0 and y1 >= 0 and x2 <= width and y2 <= height):
            raise _field_error(
                ["body", "prompt", "box_2d"],
                f"box {list(prompt.box_2d)} is not inside the {width}x{height} image",
            )
    if prompt.point_2d is not None:
        x, y = prompt.point_2d
        if not (0 <= x <= width and 0 <= y <= height):
            raise _field_error(
                ["body", "prompt", "point_2d"],
                f"point {list(prompt.point_2d)} is not inside the {width}x{height} image",
            )


def _finite_or_none(values: torch.Tensor) -> list[float] | None:
    return values.tolist() if bool(torch.isfinite(values).all()) else None


def detection_from_prediction(
    pred: Box3DPrediction, K: np.ndarray, width: int, height: int, include: set[str]
) -> Detection:
    """The response object for one predicted box, all geometry from ``model/geometry.py``.

    K: (3, 3) intrinsics of the uploaded ``width x height`` image. ``include`` may hold
    ``"corners_2d"`` (with ``corners_in_front``) and ``"corners_3d"``. Raises ``ProblemError``
    422 if the box is not finite (only possible with extreme intrinsics).
    """
    center = torch.tensor(pred.center, dtype=torch.float64)  # (3,)
    size = torch.tensor(pred.size, dtype=torch.float64)  # (3,) length, height, width
    R = torch.tensor(pred.rotation, dtype=torch.float64)  # (3, 3)
    Kt = torch.as_tensor(K, dtype=torch.float64)  # (3, 3)
    values = (center, size, R, torch.tensor((*pred.center_2d, pred.depth), dtype=torch.float64))
    if not all(bool(torch.isfinite(v).all()) for v in values):
        raise ProblemError(422, detail="the predicted box is not finite for these intrinsics")
    corners = geometry.box_corners(center, size, R)  # (8, 3)
    bbox = _finite_or_none(geometry.bbox_2d_from_box(center, size, R, Kt, width, height))  # (4,)
    quaternion = geometry.matrix_to_quaternion(R)  # (4,) w, x, y, z
    length, box_height, box_width = size.tolist()
    extra: dict[str, Any] = {}
    if "corners_3d" in include:
        extra["corners_3d"] = corners.tolist()
    if "corners_2d" in include:
        uv = geometry.project_points(corners, Kt)  # (8, 2)
        finite = torch.isfinite(uv).all(dim=-1)  # (8,)
        extra["corners_2d"] = [
            point if ok else None for point, ok in zip(uv.tolist(), finite.tolist(), strict=True)
        ]
        extra["corners_in_front"] = geometry.corners_in_front(corners).tolist()
    return Detection(
        label=pred.label,
        center_2d=pred.center_2d,
        depth=pred.depth,
        box_3d=Box3D(
            center=pred.center,
            size=Size3D(length=length, width=box_width, height=box_height),
            rotation=Rotation(matrix=R.tolist(), quaternion_wxyz=quaternion.tolist()),
        ),
        bbox_2d=bbox,
        depth_sources=list(pred.depth_sources),
        **extra,
    )
