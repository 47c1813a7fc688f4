"""Procedural 3D-grounding scenes in the style of the paper's IG3D data (LLMI3D, "IG3D dataset").

A scene is a pinhole camera with widely varying intrinsics (horizontal FOV 28°–100°, i.e. a
4.7× range of ``fx / W``; image sizes and aspect ratios vary; principal point jitter) standing
``h`` metres above a textured ground plane, looking slightly down at 1–6 cuboid objects of
category-typical sizes and named colours. Everything is rendered with OpenCV in a few ms:

- background: per-pixel ray / ground-plane intersection (checker, tile or noise texture with
  distance anti-aliasing and fog) under a sky or wall gradient;
- objects: Lambert + ambient shaded faces, back-face culled, clipped against the near plane,
  drawn far to near (painter's order) with darkened edges and a soft contact shadow;
- an ID buffer drawn with the same polygons gives each object's visible fraction and the
  scene's instance mask; the object-level depth map follows the paper ("pixels inside an
  object's 2D box get its depth"; where boxes overlap the nearest object wins).

Frames: the *world* frame is the gravity-aligned camera frame (+x right, +y down, +z forward,
camera at the origin, ground plane ``y = h``); the camera is pitched down by ``pitch`` (and
rolled a little): ``p_cam = R_wc p_world``. Annotations are in the camera frame (DESIGN §3).
Every scene is a pure function of its integer seed.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from model import geometry
from model.data.prompts import describe, sample_grounding
from model.data.types import GroundingSample, ObjectAnnotation, PromptKind, Scene
from model.geometry.size_priors import SIZE_PRIORS, SYNTHETIC_SIZES

logger = logging.getLogger(__name__)

__all__ = [
    "ALL_CATEGORY_SIZES",
    "CATEGORY_SIZES",
    "COMPOSITES",
    "EXTRA_CATEGORIES",
    "PALETTE",
    "SyntheticConfig",
    "SyntheticDataset",
    "draw_boxes",
    "export_omni3d",
    "generate_scene",
]

# Typical (length, height, width) in metres: extents along the object's local (x, y, z). The
# table lives beside the real-world priors (model/geometry/size_priors.py says why it is apart).
CATEGORY_SIZES = SYNTHETIC_SIZES

# Categories the generator can also draw, with the real-world size table's means
# (model/geometry/size_priors.py): outdoor and indoor classes of KITTI, nuScenes and SUN RGB-D.
# They are
# not in `SyntheticConfig.categories` by default, so the default scenes (and the seeds the shipped
# model was measured on) stay as they were; `--synthetic 'categories=[...]'` asks for them.
EXTRA_CATEGORIES = (
    "pedestrian",
    "cyclist",
    "van",
    "truck",
    "bus",
    "motorcycle",
    "traffic cone",
    "night stand",
    "desk",
    "dresser",
    "toilet",
    "bathtub",
)
ALL_CATEGORY_SIZES: dict[str, tuple[float, float, float]] = {
    **CATEGORY_SIZES,
    **{c: SIZE_PRIORS[c] for c in EXTRA_CATEGORIES},
}

# Composite shapes (`SyntheticConfig.shapes="composite"`): a category drawn as several boxes, each
# (x0, x1, y0, y1, z0, z1) as fractions of the object's (L, H, W) around its centre (y down), and
# a colour: None = the object's colour, else a fixed material (glass, tyre, skin). Categories not
# listed stay one cuboid. A car is a body, a glass cabin and four wheels; a person has legs, a
# torso and a head; a table a top and legs. The annotation is the whole object's box.
_GLASS, _TYRE, _SKIN = (45.0, 55.0, 65.0), (22.0, 22.0, 24.0), (205.0, 165.0, 135.0)
_WHEELS = tuple(
    (x0, x0 + 0.24, 0.15, 0.5, z0, z0 + 0.14, _TYRE) for x0 in (-0.44, 0.2) for z0 in (-0.51, 0.37)
)
_LEGS = tuple(
    (x0, x0 + 0.08, -0.42, 0.5, z0, z0 + 0.08, None) for x0 in (-0.48, 0.4) for z0 in (-0.48, 0.4)
)
COMPOSITES: dict[str, tuple[tuple[float, float, float, float, float, float, object], ...]] = {
    "car": (
        (-0.5, 0.5, -0.12, 0.36, -0.5, 0.5, None),
        (-0.32, 0.2, -0.5, -0.12, -0.44, 0.44, _GLASS),
        *_WHEELS,
    ),
    "van": (
        (-0.5, 0.5, -0.5, 0.36, -0.5, 0.5, None),
        (0.36, 0.505, -0.42, -0.08, -0.44, 0.44, _GLASS),
        (-0.3, 0.3, -0.42, -0.12, -0.505, 0.505, _GLASS),
        *_WHEELS,
    ),
    "bus": (
        (-0.5, 0.5, -0.5, 0.36, -0.5, 0.5, None),
        (-0.47, 0.47, -0.4, -0.08, -0.505, 0.505, _GLASS),
        *_WHEELS,
    ),
    "truck": (
        (-0.5, 0.22, -0.5, 0.36, -0.5, 0.5, None),
        (0.24, 0.5, -0.2, 0.36, -0.48, 0.48, None),
        (0.3, 0.505, -0.2, 0.0, -0.42, 0.42, _GLASS),
        *_WHEELS,
    ),
    "pedestrian": (
        (-0.2, 0.2, 0.05, 0.5, -0.4, -0.06, _TYRE),
        (-0.2, 0.2, 0.05, 0.5, 0.06, 0.4, _TYRE),
        (-0.3, 0.3, -0.36, 0.05, -0.5, 0.5, None),
        (-0.22, 0.22, -0.5, -0.36, -0.22, 0.22, _SKIN),
    ),
    "cyclist": (
        (-0.5, -0.12, 0.1, 0.5, -0.08, 0.08, _TYRE),
        (0.12, 0.5, 0.1, 0.5, -0.08, 0.08, _TYRE),
        (-0.2, 0.2, -0.35, 0.15, -0.5, 0.5, None),
        (-0.12, 0.12, -0.5, -0.35, -0.25, 0.25, _SKIN),
    ),
    "table": ((-0.5, 0.5, -0.5, -0.42, -0.5, 0.5, None), *_LEGS),
    "desk": ((-0.5, 0.5, -0.5, -0.42, -0.5, 0.5, None), *_LEGS),
    "chair": (
        (-0.5, 0.5, -0.02, 0.08, -0.5, 0.5, None),
        (-0.5, -0.38, -0.5, -0.02, -0.5, 0.5, None),
        *(
            (x0, x0 + 0.1, 0.08, 0.5, z0, z0 + 0.1, None)
            for x0 in (-0.5, 0.4)
            for z0 in (-0.5, 0.4)
        ),
    ),
}

# Named colours, RGB. Distinct enough that a caption's colour word is unambiguous.
PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (200, 35, 35),
    "green": (40, 160, 60),
    "blue": (40, 75, 210),
    "yellow": (235, 205, 40),
    "white": (235, 235, 230),
    "black": (35, 35, 38),
    "orange": (240, 130, 30),
    "purple": (130, 50, 175),
    "brown": (125, 80, 40),
    "pink": (240, 140, 185),
    "cyan": (40, 195, 205),
    "grey": (125, 125, 125),
}

# Face k of a box: corner indices (DESIGN §3 order) and the outward normal in local axes.
_FACES = (
    ((0, 1, 2, 3), (0.0, 0.0, -1.0)),
    ((4, 5, 6, 7), (0.0, 0.0, 1.0)),
    ((0, 1, 5, 4), (0.0, -1.0, 0.0)),  # top (y is down)
    ((3, 2, 6, 7), (0.0, 1.0, 0.0)),  # bottom
    ((0, 3, 7, 4), (-1.0, 0.0, 0.0)),
    ((1, 2, 6, 5), (1.0, 0.0, 0.0)),
)
_EDGES = (  # the 12 box edges: the z- face, the z+ face, then the four joining them
    *((0, 1), (1, 2), (2, 3), (3, 0)),
    *((4, 5), (5, 6), (6, 7), (7, 4)),
    *((0, 4), (1, 5), (2, 6), (3, 7)),
)
_SHIFT = 4  # cv2 sub-pixel bits: polygon vertices are given in 1/16 pixel


def _check_range(name: str, value: tuple[float, float], lo: float, hi: float) -> None:
    if len(value) != 2 or not (lo <= value[0] <= value[1] <= hi):
        raise ValueError(f"{name} must be (min, max) with {lo} <= min <= max <= {hi}, got {value}")


@dataclass(frozen=True)
class SyntheticConfig:
    """Ranges the scene generator samples from. Checked on construction."""

    width_range: tuple[int, int] = (160, 384)  # image width, pixels (kept small: training speed)
    aspect_range: tuple[float, float] = (0.5, 2.0)  # width / height, sampled log-uniformly
    max_side: int = 384  # caps the long side (tall images would otherwise reach 768 px)
    hfov_deg_range: tuple[float, float] = (28.0, 100.0)  # fx / W from 1.99 down to 0.42
    principal_jitter: float = 0.05  # cx, cy = centre ± this fraction of W, H
    camera_height_range: tuple[float, float] = (1.0, 2.0)  # metres above the ground
    camera_pitch_deg_range: tuple[float, float] = (-2.0, 10.0)  # positive looks down
    camera_roll_deg: float = 2.0  # roll uniform in ±this
    depth_range: tuple[float, float] = (1.0, 60.0)  # object centre Z, metres
    objects_range: tuple[int, int] = (1, 6)
    categories: tuple[str, ...] = tuple(CATEGORY_SIZES)
    colours: tuple[str, ...] = tuple(PALETTE)
    size_jitter: float = 0.15  # each extent × (1 ± this), on top of a ±this overall scale
    max_tilt_deg: float = 5.0  # object pitch / roll uniform in ±this
    min_box_px: float = 8.0  # smallest projected 2D box height we place an object at
    max_box_fraction: float = 0.6  # largest clipped 2D box area, as a fraction of the image
    min_corner_depth: float = 0.3  # every corner of an annotated box has Z above this
    near: float = 0.05  # near clipping plane of the renderer, metres
    noise_sigma: float = 3.0  # sensor noise, grey levels
    tries_per_object: int = 40
    # Chance that a new object copies an earlier one's category (and, half the time, colour):
    # look-alikes are what make captions need colours and spatial relations.
    lookalike_prob: float = 0.4
    # "cuboid": every object one shaded box (the scenes the shipped model trained on);
    # "composite": the categories in COMPOSITES drawn as their parts (body, glass, wheels, ...).
    shapes: str = "cuboid"

    def __post_init__(self) -> None:
        _check_range("width_range", self.width_range, 16, 8192)
        _check_range("aspect_range", self.aspect_range, 0.05, 20.0)
        if self.max_side < self.width_range[0]:
            raise ValueError(f"max_side must be >= the smallest width, got {self.max_side}")
        _check_range("hfov_deg_range", self.hfov_deg_range, 1.0, 170.0)
        if not 0 <= self.principal_jitter < 0.5:
            raise ValueError(f"principal_jitter must be in [0, 0.5), got {self.principal_jitter}")
        _check_range("camera_height_range", self.camera_height_range, 0.05, 100.0)
        _check_range("camera_pitch_deg_range", self.camera_pitch_deg_range, -45.0, 45.0)
        if not 0 <= self.camera_roll_deg <= 45:
            raise ValueError(f"camera_roll_deg must be in [0, 45], got {self.camera_roll_deg}")
        _check_range("depth_range", self.depth_range, 0.1, 1e4)
        _check_range("objects_range", self.objects_range, 1, 254)  # uint8 ID buffer
        unknown = [c for c in self.categories if c not in ALL_CATEGORY_SIZES]
        if not self.categories or unknown:
            raise ValueError(f"categories must be a non-empty subset of {list(ALL_CATEGORY_SIZES)}")
        if self.shapes not in ("cuboid", "composite"):
            raise ValueError(f"shapes must be 'cuboid' or 'composite', got {self.shapes!r}")
        unknown = [c for c in self.colours if c not in PALETTE]
        if not self.colours or unknown:
            raise ValueError(f"colours must be a non-empty subset of {list(PALETTE)}")
        if not 0 <= self.size_jitter < 0.5:
            raise ValueError(f"size_jitter must be in [0, 0.5), got {self.size_jitter}")
        if not 0 <= self.max_tilt_deg <= 20:
            raise ValueError(f"max_tilt_deg must be in [0, 20], got {self.max_tilt_deg}")
        if not self.min_box_px > 0 or not 0 < self.max_box_fraction <= 1:
            raise ValueError(
                f"need min_box_px > 0 and 0 < max_box_fraction <= 1, got "
                f"{self.min_box_px}, {self.max_box_fraction}"
            )
        if not 0 < self.near < self.min_corner_depth:
            raise ValueError(
                f"need 0 < near < min_corner_depth, got {self.near}, {self.min_corner_depth}"
            )
        if not 0 <= self.lookalike_prob <= 1:
            raise ValueError(f"lookalike_prob must be in [0, 1], got {self.lookalike_prob}")
        if self.noise_sigma < 0 or self.tries_per_object < 1:
            raise ValueError(
                f"need noise_sigma >= 0 and tries_per_object >= 1, got "
                f"{self.noise_sigma}, {self.tries_per_object}"
            )


@dataclass
class _Camera:
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    R_wc: np.ndarray  # (3, 3) world -> camera
    camera_height: float  # ground plane at world y = camera_height


@dataclass
class _Placed:
    category: str
    colour: str
    center: np.ndarray  # (3,) camera frame
    size: np.ndarray  # (3,) (length, height, width)
    rotation: np.ndarray  # (3, 3) object -> camera
    rotation_world: np.ndarray  # (3, 3) object -> world
    corners: np.ndarray  # (8, 3) camera frame
    footprint: np.ndarray  # (4, 2) world (x, z) of the margin-inflated ground rectangle
    bbox_2d: np.ndarray = field(default_factory=lambda: np.zeros(4))


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a, dtype=np.float64))  # a copy; keeps 0-d arrays 0-d


def _sample_camera(rng: np.random.Generator, cfg: SyntheticConfig) -> _Camera:
    width = int(rng.integers(cfg.width_range[0], cfg.width_range[1] + 1))
    aspect = math.exp(rng.uniform(math.log(cfg.aspect_range[0]), math.log(cfg.aspect_range[1])))
    height = round(width / aspect)
    scale = min(1.0, cfg.max_side / max(width, height))
    width, height = max(8, round(width * scale)), max(8, round(height * scale))
    hfov = math.radians(rng.uniform(*cfg.hfov_deg_range))
    f = (width / 2) / math.tan(hfov / 2)  # fx = fy: square pixels
    cx = width * (0.5 + rng.uniform(-cfg.principal_jitter, cfg.principal_jitter))
    cy = height * (0.5 + rng.uniform(-cfg.principal_jitter, cfg.principal_jitter))
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    pitch = math.radians(rng.uniform(*cfg.camera_pitch_deg_range))
    roll = math.radians(rng.uniform(-cfg.camera_roll_deg, cfg.camera_roll_deg))
    # Camera -> world: Rx(-pitch) turns the optical axis to (0, sin p, cos p), i.e. down.
    R_cw = geometry.euler_to_matrix(_t(0.0), _t(-pitch), _t(roll)).numpy()
    h = rng.uniform(*cfg.camera_height_range)
    return _Camera(width, height, K, R_cw.T.copy(), h)


def _footprint(x: float, z: float, yaw: float, half_l: float, half_w: float) -> np.ndarray:
    """World (x, z) corners of a yawed ground rectangle. -> (4, 2)"""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-half_l, -half_w], [half_l, -half_w], [half_l, half_w], [-half_l, half_w]])
    # Ry(yaw): x' = c x + s z, z' = -s x + c z
    return np.stack(
        (x + c * local[:, 0] + s * local[:, 1], z - s * local[:, 0] + c * local[:, 1]), 1
    )


def _rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quads (4, 2)."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _try_place(
    rng: np.random.Generator, cfg: SyntheticConfig, cam: _Camera, placed: list[_Placed]
) -> _Placed | None:
    original = placed[int(rng.integers(len(placed)))] if placed else None
    if original is not None and rng.uniform() >= cfg.lookalike_prob:
        original = None
    category = original.category if original else str(rng.choice(cfg.categories))
    same_colour = original is not None and rng.uniform() < 0.5
    base = np.asarray(ALL_CATEGORY_SIZES[category])
    jitter = cfg.size_jitter
    size = base * rng.uniform(1 - jitter, 1 + jitter) * rng.uniform(1 - jitter, 1 + jitter, 3)
    fx, cx = cam.K[0, 0], cam.K[0, 2]
    z_max = min(cfg.depth_range[1], cam.K[1, 1] * size[1] / cfg.min_box_px)
    if z_max <= cfg.depth_range[0]:
        return None
    # Log-uniform depth: as many near objects as far ones, in pixels' terms.
    z = math.exp(rng.uniform(math.log(cfg.depth_range[0]), math.log(z_max)))
    x = z * (rng.uniform(0, cam.width) - cx) / fx  # roughly inside the horizontal FOV
    yaw = rng.uniform(-math.pi, math.pi)
    tilt = math.radians(cfg.max_tilt_deg)
    R_world = geometry.euler_to_matrix(_t(yaw), *_t(rng.uniform(-tilt, tilt, 2))).numpy()
    # Rest the lowest corner on the ground: drop = largest world-y of R · (signs ⊙ size / 2).
    local = np.asarray(geometry.CORNER_SIGNS, dtype=np.float64) * size / 2  # (8, 3)
    drop = (local @ R_world.T)[:, 1].max()
    center_world = np.array([x, cam.camera_height - drop, z])
    center = cam.R_wc @ center_world
    rotation = cam.R_wc @ R_world
    if not cfg.depth_range[0] <= center[2] <= cfg.depth_range[1]:
        return None
    corners = geometry.box_corners(_t(center), _t(size), _t(rotation)).numpy()  # (8, 3)
    if corners[:, 2].min() < cfg.min_corner_depth:
        return None
    uv = geometry.project_points(_t(center[None]), _t(cam.K)).numpy()[0]  # (2,)
    if not (0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height):
        return None
    box = geometry.bbox_2d_from_box(
        _t(center), _t(size), _t(rotation), _t(cam.K), cam.width, cam.height
    ).numpy()
    area = (box[2] - box[0]) * (box[3] - box[1])
    if box[3] - box[1] < cfg.min_box_px / 2 or area > cfg.max_box_fraction * cam.width * cam.height:
        return None
    # Inflate the footprint so that the ±tilt cannot make boxes touch in 3D.
    margin = 0.05 + size[1] * math.sin(tilt)
    footprint = _footprint(x, z, yaw, size[0] / 2 + margin, size[2] / 2 + margin)
    if any(_rectangles_overlap(footprint, other.footprint) for other in placed):
        return None
    colour = original.colour if original and same_colour else str(rng.choice(cfg.colours))
    return _Placed(category, colour, center, size, rotation, R_world, corners, footprint, box)


def _place_objects(rng: np.random.Generator, cfg: SyntheticConfig, cam: _Camera) -> list[_Placed]:
    wanted = int(rng.integers(cfg.objects_range[0], cfg.objects_range[1] + 1))
    placed: list[_Placed] = []
    tries = 0
    # Keep trying past the budget until at least one object stands: a scene is never empty.
    while len(placed) < wanted and (tries < wanted * cfg.tries_per_object or not placed):
        tries += 1
        obj = _try_place(rng, cfg, cam, placed)
        if obj is not None:
            placed.append(obj)
        if tries > 100 * cfg.tries_per_object:
            raise RuntimeError("could not place any object: check the SyntheticConfig ranges")
    return placed


def _smooth_noise(rng: np.random.Generator, height: int, width: int, cell: int) -> np.ndarray:
    """Value noise in [-1, 1]: random values on a coarse grid, bilinearly upsampled. -> (H, W)"""
    coarse = rng.uniform(-1, 1, (max(2, height // cell + 2), max(2, width // cell + 2)))
    return cv2.resize(coarse.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)


def _render_background(
    rng: np.random.Generator, cfg: SyntheticConfig, cam: _Camera, objects: list[_Placed]
) -> np.ndarray:
    """Sky / wall above the horizon, textured ground with contact shadows below, sensor noise.

    Each pixel is a blend of four colours (horizon, zenith, two ground colours) with scalar
    weight maps, composed per channel: (H, W) float32 arithmetic is several times faster than
    broadcasting (H, W, 1) against (3,). -> (H, W, 3) uint8 RGB
    """
    # float32 throughout (numpy float64 scalars would promote every (H, W) array to float64)
    H, W = cam.height, cam.width
    fx, fy, cx, cy = (np.float32(v) for v in cam.K[[0, 1, 0, 1], [0, 1, 2, 2]])
    xn = ((np.arange(W, dtype=np.float32) + np.float32(0.5) - cx) / fx)[None, :]  # (1, W)
    yn = ((np.arange(H, dtype=np.float32) + np.float32(0.5) - cy) / fy)[:, None]  # (H, 1)
    R = cam.R_wc.T.astype(np.float32)  # camera -> world
    dx = R[0, 0] * xn + R[0, 1] * yn + R[0, 2]  # (H, W): world ray of each pixel centre
    dy = R[1, 0] * xn + R[1, 1] * yn + R[1, 2]
    dz = R[2, 0] * xn + R[2, 1] * yn + R[2, 2]
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    ground = dy > 1e-4
    t = np.float32(cam.camera_height) / np.where(ground, dy, np.float32(1))  # ray meets y = h
    gx, gz, dist = t * dx, t * dz, t * norm

    hue = rng.uniform(0, 1)
    horizon = _hsv(hue + rng.uniform(-0.1, 0.1), rng.uniform(0.05, 0.3), rng.uniform(0.7, 0.95))
    if rng.uniform() < 0.6:  # sky
        zenith = _hsv(0.55 + rng.uniform(-0.05, 0.05), rng.uniform(0.3, 0.7), rng.uniform(0.6, 1))
    else:  # wall
        zenith = _hsv(hue, rng.uniform(0.05, 0.4), rng.uniform(0.4, 0.8))
    elevation = np.clip(-dy / norm * np.float32(2.5), 0, 1)  # (H, W): 0 at the horizon

    tile = np.float32(rng.uniform(0.4, 2.0))
    col_a = _hsv(rng.uniform(0, 1), rng.uniform(0.05, 0.5), rng.uniform(0.25, 0.7))
    col_b = col_a * np.float32(rng.uniform(0.55, 0.85))
    kind = rng.integers(3)
    if kind == 0:  # checker
        cells = np.floor(gx / tile).astype(np.int32) + np.floor(gz / tile).astype(np.int32)
        pattern = (cells & 1).astype(np.float32)
    elif kind == 1:  # tiles with grout lines
        px, pz = (gx / tile) % 1, (gz / tile) % 1
        grout = (np.minimum(px, 1 - px) < 0.04) | (np.minimum(pz, 1 - pz) < 0.04)
        pattern = grout.astype(np.float32)
    else:  # plain, noise only
        pattern = np.zeros_like(gx)
    # Anti-aliasing: where one pixel covers about a tile, show the pattern's mean colour.
    footprint = dist / fx / np.maximum(dy / norm, np.float32(1e-3))  # ground metres per pixel
    fade = np.clip(footprint / tile - np.float32(0.2), 0, 1)
    pattern = pattern * (1 - fade) + np.float32(pattern.mean()) * fade
    fog = 1 - np.exp(-dist / np.float32(rng.uniform(40, 150)))

    g = ground.astype(np.float32)
    weights = (  # (colour, weight map) pairs; the weights sum to 1 at every pixel
        (horizon, g * fog + (1 - g) * (1 - elevation)),
        (zenith, (1 - g) * elevation),
        (col_a, g * (1 - fog) * (1 - pattern)),
        (col_b, g * (1 - fog) * pattern),
    )
    shade = 1 + np.float32(0.08) * _smooth_noise(rng, H, W, 12)
    shade *= 1 - np.float32(0.45) * _contact_shadow_mask(cam, objects)
    noise = np.float32(cfg.noise_sigma) * rng.standard_normal((H, W), dtype=np.float32)
    channels = [sum(colour[c] * w for colour, w in weights) * shade + noise for c in range(3)]
    image = cv2.merge(channels)  # (H, W, 3) float32
    return np.clip(image, 0, 255, out=image).astype(np.uint8)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    """An HSV colour (all in [0, 1]) as RGB float32 in [0, 255]. -> (3,)"""
    hsv = np.array([[[(h % 1) * 180, s * 255, v * 255]]], dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-frame polygon (N, 3) by ``Z >= near`` -> (M, 3)."""
    out = []
    for k in range(len(poly)):
        p, q = poly[k], poly[(k + 1) % len(poly)]
        p_in, q_in = p[2] >= near, q[2] >= near
        if p_in:
            out.append(p)
        if p_in != q_in:
            out.append(p + (near - p[2]) / (q[2] - p[2]) * (q - p))
    return np.asarray(out).reshape(-1, 3)


def _to_cv(uv: np.ndarray) -> np.ndarray:
    """Our pixel coords (origin at the pixel corner) to cv2 fixed point (origin at its centre)."""
    return np.round((uv - 0.5) * (1 << _SHIFT)).astype(np.int32)


def _render_objects(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    cam: _Camera,
    objects: list[_Placed],
    image: np.ndarray,
) -> np.ndarray:
    """Draw shaded boxes onto ``image`` (H, W, 3) uint8 in place. -> ID buffer (H, W) uint8"""
    ids = np.zeros((cam.height, cam.width), dtype=np.uint8)
    elevation, azimuth = rng.uniform(0.5, 1.3), rng.uniform(-math.pi, math.pi)
    light = np.array(  # world direction towards the light, from above (-y is up)
        [
            math.cos(elevation) * math.sin(azimuth),
            -math.sin(elevation),
            math.cos(elevation) * math.cos(azimuth),
        ]
    )
    ambient = rng.uniform(0.3, 0.5)

    polygons: list[tuple[int, np.ndarray, np.ndarray]] = []  # (object, camera points, colour)
    order = sorted(range(len(objects)), key=lambda i: -float(np.linalg.norm(objects[i].center)))
    for i in order:
        obj = objects[i]
        base = np.asarray(PALETTE[obj.colour], dtype=np.float64) * rng.uniform(0.9, 1.1, 3)
        if cfg.shapes == "composite" and obj.category in COMPOSITES:
            polygons += _composite_polygons(rng, cfg, i, obj, base, light, ambient)
            continue
        for corner_ids, normal_local in _FACES:
            normal = obj.rotation @ np.asarray(normal_local)  # camera frame
            face_center = obj.corners[list(corner_ids)].mean(axis=0)
            if normal @ face_center >= 0:  # back face: its normal points away from the camera
                continue
            lambert = max(0.0, float(obj.rotation_world @ np.asarray(normal_local) @ light))
            shade = (ambient + (1 - ambient) * lambert) * rng.uniform(0.94, 1.06)
            poly = _clip_near(obj.corners[list(corner_ids)], cfg.near)
            if len(poly) >= 3:
                polygons.append((i, poly, np.clip(base * shade, 0, 255)))
    if not polygons:
        return ids
    points = np.concatenate([p for _, p, _ in polygons])  # (P, 3)
    uv_all = geometry.project_points(_t(points), _t(cam.K)).numpy()  # (P, 2)
    start = 0
    for i, poly, colour in polygons:
        pts = _to_cv(uv_all[start : start + len(poly)])
        start += len(poly)
        cv2.fillPoly(image, [pts], colour.tolist(), cv2.LINE_AA, _SHIFT)
        cv2.polylines(image, [pts], True, (colour * 0.6).tolist(), 1, cv2.LINE_AA, _SHIFT)
        cv2.fillPoly(ids, [pts], i + 1, cv2.LINE_8, _SHIFT)
    return ids


def _composite_polygons(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    index: int,
    obj: _Placed,
    base: np.ndarray,
    light: np.ndarray,
    ambient: float,
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The visible faces of a composite object's parts, far to near (painter's order)."""
    faces: list[tuple[float, np.ndarray, np.ndarray]] = []  # (distance, points, colour)
    signs = np.asarray(geometry.CORNER_SIGNS, dtype=np.float64)  # (8, 3) in ±1
    for x0, x1, y0, y1, z0, z1, material in COMPOSITES[obj.category]:
        lo, hi = np.array([x0, y0, z0]) * obj.size, np.array([x1, y1, z1]) * obj.size
        local = (lo + hi) / 2 + signs * (hi - lo) / 2  # (8, 3)
        corners = local @ obj.rotation.T + obj.center  # (8, 3) camera frame
        colour = base if material is None else np.asarray(material) * rng.uniform(0.85, 1.15)
        for corner_ids, normal_local in _FACES:
            normal = obj.rotation @ np.asarray(normal_local)
            face_center = corners[list(corner_ids)].mean(axis=0)
            if normal @ face_center >= 0:
                continue
            lambert = max(0.0, float(obj.rotation_world @ np.asarray(normal_local) @ light))
            shade = (ambient + (1 - ambient) * lambert) * rng.uniform(0.94, 1.06)
            poly = _clip_near(corners[list(corner_ids)], cfg.near)
            if len(poly) >= 3:
                dist = float(np.linalg.norm(face_center))
                faces.append((dist, poly, np.clip(colour * shade, 0, 255)))
    faces.sort(key=lambda f: -f[0])
    return [(index, poly, colour) for _, poly, colour in faces]


def _contact_shadow_mask(cam: _Camera, objects: list[_Placed]) -> np.ndarray:
    """Soft shadow under each object: its blurred ground footprint. -> (H, W) float32 in [0, 1]"""
    mask = np.zeros((cam.height, cam.width), dtype=np.float32)
    for obj in objects:
        ground = np.c_[obj.footprint[:, 0], np.full(4, cam.camera_height), obj.footprint[:, 1]]
        points = _clip_near(ground @ cam.R_wc.T, 0.1)  # (M, 3) camera frame
        if len(points) >= 3:
            uv = geometry.project_points(_t(points), _t(cam.K)).numpy()
            cv2.fillPoly(mask, [_to_cv(uv)], 1.0, cv2.LINE_AA, _SHIFT)
    return cv2.GaussianBlur(mask, (0, 0), sigmaX=max(1.0, cam.width / 150))


def _depth_map(cam: _Camera, annotations: list[ObjectAnnotation]) -> np.ndarray:
    """Object-level depth: every pixel whose centre lies in an object's 2D box gets its Z,
    the nearest object winning where boxes overlap. -> (H, W) float32, 0 = no object"""
    depth = np.zeros((cam.height, cam.width), dtype=np.float32)
    for obj in sorted(annotations, key=lambda o: -float(o.center[2])):  # far first, near last
        x1, y1, x2, y2 = obj.bbox_2d
        # pixel j's centre j + 0.5 lies in [x1, x2]  <=>  ceil(x1 - 0.5) <= j <= floor(x2 - 0.5)
        j0, j1 = math.ceil(x1 - 0.5), math.floor(x2 - 0.5)
        i0, i1 = math.ceil(y1 - 0.5), math.floor(y2 - 0.5)
        depth[max(i0, 0) : i1 + 1, max(j0, 0) : j1 + 1] = obj.center[2]
    return depth


def _check_seed(seed: int) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")


def generate_scene(seed: int, config: SyntheticConfig | None = None) -> Scene:
    """One synthetic scene, a pure function of ``seed`` (no global RNG)."""
    _check_seed(seed)
    cfg = config or SyntheticConfig()
    rng = np.random.default_rng(seed)
    cam = _sample_camera(rng, cfg)
    placed = _place_objects(rng, cfg, cam)

    image = _render_background(rng, cfg, cam, placed)  # (H, W, 3) uint8
    ids = _render_objects(rng, cfg, cam, placed, image)

    counts = np.bincount(ids.ravel(), minlength=len(placed) + 1)
    corners_2d = geometry.project_points(
        _t(np.stack([o.corners for o in placed])), _t(cam.K)
    ).numpy()  # (N, 8, 2)
    centers_2d = geometry.project_points(
        _t(np.stack([o.center for o in placed])[:, None]), _t(cam.K)
    ).numpy()[:, 0]  # (N, 2)
    annotations = []
    for k, obj in enumerate(placed):
        hull = cv2.convexHull(corners_2d[k].astype(np.float32))  # the box's full silhouette
        area = float(cv2.contourArea(hull))
        visible = min(1.0, counts[k + 1] / area) if area >= 1 else float(counts[k + 1] > 0)
        annotations.append(
            ObjectAnnotation(
                category=obj.category,
                center=obj.center,
                size=obj.size,
                rotation=obj.rotation,
                bbox_2d=obj.bbox_2d,
                center_2d=centers_2d[k],
                colour=obj.colour,
                visible_fraction=visible,
            )
        )
    return Scene(
        image=image,
        K=cam.K,
        objects=annotations,
        depth_map=_depth_map(cam, annotations),
        instance_mask=ids,
        image_id=f"synthetic-{seed}",
        ground_plane=np.r_[cam.R_wc[:, 1], -cam.camera_height],  # n · X = h, n = R_wc (0, 1, 0)
    )


def _derived_seed(*entropy: int) -> int:
    return int(np.random.SeedSequence(list(entropy)).generate_state(1, np.uint64)[0])


class SyntheticDataset(Sequence[GroundingSample]):
    """``n`` grounding samples generated on the fly; sample ``i`` depends on ``(seed, i)`` only."""

    def __init__(
        self,
        seed: int,
        n: int,
        config: SyntheticConfig | None = None,
        prompt_kinds: Sequence[PromptKind] = ("caption", "box", "point", "vqa"),
    ) -> None:
        _check_seed(seed)
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        kinds = tuple(prompt_kinds)
        bad = [k for k in kinds if k not in ("caption", "box", "point", "vqa")]
        if not kinds or bad:
            raise ValueError(f"prompt_kinds must be non-empty, from caption/box/point/vqa: {kinds}")
        self.seed, self.n, self.config, self.prompt_kinds = (
            seed,
            n,
            config or SyntheticConfig(),
            kinds,
        )

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> GroundingSample:  # type: ignore[override]
        if isinstance(index, slice):
            raise TypeError("SyntheticDataset does not support slicing")
        if not -self.n <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} samples")
        index %= self.n
        # A scene whose objects admit no prompt of the asked kinds (e.g. two identical chairs
        # side by side, caption-only) is replaced by the next attempt: still a function of i.
        for attempt in range(16):
            scene = generate_scene(_derived_seed(self.seed, index, attempt), self.config)
            scene.image_id = f"synthetic-{self.seed}-{index}"
            rng = np.random.default_rng([self.seed, index, attempt, 1])
            sample = sample_grounding(scene, rng, self.prompt_kinds)
            if sample is not None:
                return sample
        raise RuntimeError(f"no {self.prompt_kinds} prompt for sample {index} after 16 scenes")

    def __iter__(self) -> Iterator[GroundingSample]:
        return (self[i] for i in range(self.n))

    def scene(self, index: int) -> Scene:
        return self[index].scene


def export_omni3d(dataset: SyntheticDataset, out_dir: str | Path) -> Path:
    """Write the dataset's scenes as PNGs + an Omni3D-style JSON (with unique captions where an
    object has one). Returns the JSON path; ``load_omni3d`` reads it back."""
    from model.data.omni3d import write_omni3d  # late: omni3d needs nothing from here

    def scenes() -> Iterator[Scene]:
        for i in range(len(dataset)):
            scene = dataset.scene(i)
            rng = np.random.default_rng([dataset.seed, i, 2])
            for k, obj in enumerate(scene.objects):
                ref = describe(scene, k, rng)
                obj.caption = ref.text if ref is not None else None
            yield scene

    return write_omni3d(scenes(), out_dir)


def draw_boxes(scene: Scene) -> np.ndarray:
    """The scene's image with each 3D box's projected edges and label. -> (H, W, 3) uint8 RGB"""
    image = scene.image.copy()
    for k, obj in enumerate(scene.objects):
        corners = geometry.box_corners(_t(obj.center), _t(obj.size), _t(obj.rotation))
        uv = geometry.project_points(corners, _t(scene.K)).numpy()  # (8, 2)
        colour = (255, 255, 0) if k % 2 == 0 else (0, 255, 255)
        for a, b in _EDGES:
            p, q = _to_cv(uv[a]), _to_cv(uv[b])
            cv2.line(image, tuple(p.tolist()), tuple(q.tolist()), colour, 1, cv2.LINE_AA, _SHIFT)
        u, v = obj.center_2d
        cv2.circle(image, (int(u), int(v)), 2, (255, 0, 255), -1)
        label = f"{obj.colour or ''} {obj.category}".strip()
        x1, y1 = int(obj.bbox_2d[0]), max(8, int(obj.bbox_2d[1]) - 2)
        cv2.putText(image, label, (x1, y1), cv2.FONT_HERSHEY_SIMPLEX, 0.3, colour, 1, cv2.LINE_AA)
    return image


def _montage(images: list[np.ndarray], cell: int = 256, cols: int = 4) -> np.ndarray:
    """Letterbox each image into a ``cell`` square and tile them. -> (rows·cell, cols·cell, 3)"""
    rows = math.ceil(len(images) / cols)
    out = np.full((rows * cell, cols * cell, 3), 24, dtype=np.uint8)
    for k, img in enumerate(images):
        s = cell / max(img.shape[:2])
        small = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)))
        r, c = divmod(k, cols)
        y0 = r * cell + (cell - small.shape[0]) // 2
        x0 = c * cell + (cell - small.shape[1]) // 2
        out[y0 : y0 + small.shape[0], x0 : x0 + small.shape[1]] = small
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render synthetic scenes with their 3D boxes.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--count", type=int, default=8, help="scenes in the montage")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = parser.parse_args(argv)
    images = [draw_boxes(generate_scene(args.seed + k)) for k in range(args.count)]
    cv2.imwrite(str(args.out), cv2.cvtColor(_montage(images), cv2.COLOR_RGB2BGR))
    logging.basicConfig(level=logging.INFO)
    logger.info("wrote %d scenes to %s", args.count, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
