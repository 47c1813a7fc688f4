"""Checks of a request that need the image size (DESIGN sections 3 and 4), run once the header
is read: the camera resolved for the image (``resolve_camera``: K, its echo, the ground plane)
and the prompt inside the image (``check_prompt_geometry``).

The wire models themselves (shape and number checks) are ``service/protocol.py``'s. Torch and
the model's geometry load on the first ``resolve_camera`` call, not on import: the routes import
the pipeline that calls this, and a server has loaded them with its model by then.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from service.errors import ProblemError
from service.protocol import DEFAULT_FOV_DEG, Camera, CameraOut, Prompt

# A principal point may sit off-centre (crops), but not more than one image size outside it.
PRINCIPAL_POINT_MARGIN = 1.0
# Focal lengths outside [0.01, 1000] x the longer image side are FOVs of ~178 deg or ~0.06 deg:
# nonsense that only makes the back-projection overflow.
FOCAL_RANGE = (0.01, 1000.0)


def _field_error(loc: list[str | int], msg: str) -> ProblemError:
    return ProblemError(
        422,
        detail=f"{'.'.join(map(str, loc))}: {msg}",
        errors=[{"loc": loc, "msg": msg, "type": "value_error"}],
    )


def resolve_camera(camera: Camera | None, width: int, height: int) -> tuple[np.ndarray, CameraOut]:
    """(3, 3) float64 K of the uploaded image and its echo; 422 for implausible intrinsics.

    The 422 names the field the client sent (``fx``, ``K``, ``fov_deg``, ``ground_plane``). The
    server's own default (60 deg, nothing sent) is never refused: a 1 x 16000 strip gets it too.
    """
    import torch

    from model import geometry
    from model.geometry.ground_plane import normalise_plane

    lo, hi = FOCAL_RANGE
    side = max(width, height)
    if camera is None or (camera.K is None and camera.fx is None):
        given = camera is not None and camera.fov_deg is not None
        fov = camera.fov_deg if given and camera is not None else DEFAULT_FOV_DEG
        assert fov is not None
        half = math.tan(math.radians(fov) / 2)
        # fx = (W/2) / tan(fov/2); a tiny fov underflows tan to 0 (or fx to inf)
        if given and not (half > 0 and lo * side <= (width / 2) / half <= hi * side):
            raise _field_error(
                ["body", "camera", "fov_deg"],
                f"a {fov:g} deg field of view is implausible for a {width}x{height} image",
            )
        K = geometry.default_intrinsics(width, height, fov).numpy()  # (3, 3)
        source: Literal["provided", "default_fov"] = "provided" if given else "default_fov"
        check_focal = False
        prefix = ["body", "camera", "fov_deg"]
    elif camera.K is not None:
        K = np.asarray(camera.K, dtype=np.float64)  # (3, 3)
        source, check_focal = "provided", True
        prefix = ["body", "camera", "K"]
    else:
        assert camera.fx and camera.fy and camera.cx is not None and camera.cy is not None
        K = np.array(
            [[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]]
        )  # (3, 3)
        source, check_focal = "provided", True
        prefix = ["body", "camera"]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for name, f in (("fx", fx), ("fy", fy)):
        if check_focal and not lo * side <= f <= hi * side:
            raise _field_error(
                [*prefix, name] if prefix[-1] == "camera" else prefix,
                f"focal length {name} = {f:g} px is implausible for a {width}x{height} image "
                f"(allowed {lo * side:g} to {hi * side:g})",
            )
    m = PRINCIPAL_POINT_MARGIN
    for name, c, extent in (("cx", cx, width), ("cy", cy, height)):
        if check_focal and not -m * extent <= c <= (1 + m) * extent:
            raise _field_error(
                [*prefix, name] if prefix[-1] == "camera" else prefix,
                f"principal point {name} = {c:g} is far outside the image (0 to {extent})",
            )
    plane = None
    if camera is not None and camera.ground_plane is not None:
        try:
            normal, distance = normalise_plane(
                torch.tensor(camera.ground_plane, dtype=torch.float64)
            )
        except ValueError as exc:
            raise _field_error(["body", "camera", "ground_plane"], str(exc)) from None
        plane = (*(float(x) for x in normal), -float(distance))
    provided = None if plane is None else "provided"
    return K, CameraOut(
        fx=fx, fy=fy, cx=cx, cy=cy, source=source, ground_plane=plane, ground_plane_source=provided
    )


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
