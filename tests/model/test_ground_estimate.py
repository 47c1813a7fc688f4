"""The camera's ground plane from objects standing on it (model/geometry/ground_plane.py
`estimate_ground`, model/pipeline/detector.py `ground_from_detections`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model import geometry
from model.geometry.ground_plane import (
    GroundEstimate,
    estimate_ground,
    normalise_plane,
    standing_height,
)
from model.geometry.size_priors import ALL_PRIORS
from model.pipeline.detector import Detection, ground_from_detections

W, H = 1242, 375
K = np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]])


def camera_from_level(pitch: float) -> np.ndarray:
    """Rotation taking a level camera's coordinates (y down) to one pitched down by `pitch`."""
    c, s = math.cos(pitch), math.sin(pitch)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def standing_box(
    category: str, x: float, z: float, yaw: float, height: float, pitch: float, lift: float = 0.0
) -> tuple[float, float, float, float]:
    """The 2D box of a `category` object of the table's size standing on the ground (or `lift`
    metres above it) at (x, z) of a level frame, seen by a camera `height` above the ground
    pitched down by `pitch`."""
    size = torch.tensor(ALL_PRIORS[category], dtype=torch.float64)
    centre = torch.tensor([x, height - lift - float(size[1]) / 2, z], dtype=torch.float64)
    corners = geometry.box_corners(centre, size, geometry.yaw_to_matrix(torch.tensor(yaw)))
    corners = corners @ torch.from_numpy(camera_from_level(pitch)).T
    uv = geometry.project_points(corners, torch.from_numpy(K)).numpy()
    return (*uv.min(0), *uv.max(0))  # type: ignore[return-value]


SCENE = [  # (category, x, z, yaw): a street of cars and people 8 to 45 m away
    ("car", -3.0, 9.0, 0.3),
    ("car", 3.5, 14.0, 1.6),
    ("pedestrian", -1.5, 18.0, 0.0),
    ("car", -4.0, 25.0, 2.8),
    ("pedestrian", 4.0, 30.0, 1.0),
    ("car", 2.0, 45.0, 0.1),
]


@pytest.mark.parametrize(("height", "pitch_deg"), [(1.65, 0.0), (1.5, 3.0), (1.2, -2.0)])
def test_the_cameras_height_and_pitch_come_back_from_the_bottom_contacts(
    height: float, pitch_deg: float
) -> None:
    pitch = math.radians(pitch_deg)
    boxes = [standing_box(c, x, z, yaw, height, pitch) for c, x, z, yaw in SCENE]
    est = estimate_ground(boxes, [c for c, *_ in SCENE], K, H)
    assert est is not None
    # The objects are exactly the table's size: what is left is the 1/Z ≈ box height / H
    # approximation (a box has depth) and the pitch's foreshortening.
    assert est.height == pytest.approx(height, rel=0.05)
    assert math.degrees(est.pitch) == pytest.approx(pitch_deg, abs=0.5)
    assert est.n_used == len(SCENE)


def test_one_object_off_the_ground_does_not_move_the_plane() -> None:
    """A car on a 3 m high platform: Huber's weights leave it out, a plain fit would not."""
    height, pitch = 1.65, math.radians(1.0)
    scene = [*SCENE, ("car", 0.5, 20.0, 0.0)]
    boxes = [standing_box(c, x, z, yaw, height, pitch) for c, x, z, yaw in SCENE]
    boxes.append(standing_box("car", 0.5, 20.0, 0.0, height, pitch, lift=3.0))
    est = estimate_ground(boxes, [c for c, *_ in scene], K, H)
    assert est is not None
    assert est.height == pytest.approx(height, rel=0.06)
    assert math.degrees(est.pitch) == pytest.approx(1.0, abs=0.6)
    assert est.n_used == len(SCENE)  # the lifted car's weight is cut


def test_the_plane_is_the_ground_plane_convention_of_model_ground() -> None:
    est = GroundEstimate(
        height=1.5, pitch=math.radians(4.0), covariance=((1e-3, 0.0), (0.0, 1e-5)), n_used=3
    )
    normal, distance = normalise_plane(torch.tensor(est.plane, dtype=torch.float64))
    np.testing.assert_allclose(
        normal.numpy(), [0.0, math.cos(math.radians(4.0)), math.sin(math.radians(4.0))]
    )
    assert float(distance) == pytest.approx(1.5)
    # A contact far away is less certain than one nearby (σ_g / Z falls, σ_t stays).
    assert est.sigma_angle(5.0) > est.sigma_angle(50.0) >= math.sqrt(1e-5) - 1e-12


def test_too_few_or_unusable_objects_give_no_plane() -> None:
    box = standing_box("car", 0.0, 12.0, 0.0, 1.65, 0.0)
    assert estimate_ground([box], ["car"], K, H) is None  # one object
    bottle = standing_box("car", 3.0, 20.0, 0.0, 1.65, 0.0)
    assert (
        estimate_ground([box, bottle], ["car", "bottle"], K, H) is None
    )  # bottles stand on tables
    same = standing_box("car", 4.0, 12.0, 0.0, 1.65, 0.0)
    assert estimate_ground([box, same], ["car", "car"], K, H) is None  # one distance: no pitch
    cut = (box[0], box[1], box[2], float(H))  # at the bottom edge: its height is not seen
    far = standing_box("car", 3.0, 30.0, 0.0, 1.65, 0.0)
    assert estimate_ground([cut, far], ["car", "car"], K, H) is None
    with pytest.raises(ValueError, match="categories"):
        estimate_ground([box], [], K, H)


def test_an_impossible_camera_is_refused() -> None:
    """Two 'pedestrians' whose boxes put the camera 40 m up: not a camera a request has."""
    a = standing_box("pedestrian", 0.0, 10.0, 0.0, 40.0, 0.0)
    b = standing_box("pedestrian", 1.0, 20.0, 0.0, 40.0, 0.0)
    assert estimate_ground([a, b], ["pedestrian", "pedestrian"], K, 4000) is None


def test_detections_feed_the_estimate_without_vehicles_or_weak_scores() -> None:

    boxes = [standing_box(c, x, z, yaw, 1.65, 0.0) for c, x, z, yaw in SCENE]
    dets = [
        Detection(b, "Car" if c == "car" else "Person", c, 0.9)
        for b, (c, *_) in zip(boxes, SCENE, strict=True)
    ]
    est = ground_from_detections(dets, K, H, 0.5)
    assert est is not None and est.height == pytest.approx(1.65, rel=0.05)
    weak = [Detection(d.box, d.label, d.category, 0.3) for d in dets]
    assert ground_from_detections(weak, K, H, 0.5) is None
    vehicles = [Detection(d.box, "Vehicle", "car", 0.9) for d in dets]
    assert ground_from_detections(vehicles, K, H, 0.5) is None


@pytest.mark.parametrize("pitch_deg", [0.0, 2.0, -1.5])
def test_with_the_rigs_height_held_the_pitch_alone_comes_back(pitch_deg: float) -> None:
    """`known_height`: a rig that knows its height (1.65 m) but not the road's slope under it
    gets the pitch from the boxes, the height as given."""
    pitch = math.radians(pitch_deg)
    boxes = [standing_box(c, x, z, yaw, 1.65, pitch) for c, x, z, yaw in SCENE]
    est = estimate_ground(boxes, [c for c, *_ in SCENE], K, H, known_height=1.65)
    assert est is not None and est.height == 1.65
    assert math.degrees(est.pitch) == pytest.approx(pitch_deg, abs=0.3)
    (_, _), (_, var_t) = est.covariance
    assert 0.0 < var_t < math.radians(0.5) ** 2  # six objects pin the pitch
    # A wrong height is not what moves the pitch: the same boxes seen from 1.65 m, held at
    # 1.65 m, agree with the free fit's pitch.
    free = estimate_ground(boxes, [c for c, *_ in SCENE], K, H)
    assert free is not None and est.pitch == pytest.approx(free.pitch, abs=math.radians(0.5))
    assert estimate_ground(boxes[:1], ["car"], K, H, known_height=1.65) is None  # one object
    assert estimate_ground(boxes, [c for c, *_ in SCENE], K, H, known_height=50.0) is None


def test_prompt_boxes_stand_in_for_the_detections_they_overlap() -> None:
    """`given`: the client's box of an object replaces the detector's (here a detection whose
    bottom edge is 25 px too high, as an occluded car's is), and adds the objects it missed."""
    pitch = math.radians(1.0)
    boxes = [standing_box(c, x, z, yaw, 1.65, pitch) for c, x, z, yaw in SCENE]
    cats = [c for c, *_ in SCENE]
    label = {"car": "car", "pedestrian": "person"}
    wrong = [(b[0], b[1], b[2], b[3] - 25.0) for b in boxes[:3]]
    dets = [Detection(b, label[c], c, 0.9) for b, c in zip(wrong, cats[:3], strict=True)]
    given = list(zip(boxes, cats, strict=True))
    est = ground_from_detections(dets, K, H, 0.5, given=given)
    truth = estimate_ground(boxes, cats, K, H)
    assert est is not None and truth is not None
    assert est.height == pytest.approx(truth.height, rel=1e-9)
    assert est.pitch == pytest.approx(truth.pitch, abs=1e-9)
    biased = ground_from_detections(dets, K, H, 0.5, given=given[3:])
    assert biased is not None and abs(biased.height - truth.height) > 1e-3  # kept, they bias it
    # Only prompt boxes: the same estimate as from the table's categories directly.
    alone = ground_from_detections([], K, H, 0.5, given=given)
    assert alone is not None and alone.height == pytest.approx(truth.height, rel=1e-9)


def test_a_standing_objects_height_is_measured_on_the_estimated_ground() -> None:
    """`standing_height`: the estimate's row equation solved for an object's height. A van
    among the street's cars measures a van's height, a far car a car's with a wider error; a
    box cut by the image's edge or standing above the horizon is not measured."""
    height, pitch = 1.5, math.radians(2.0)
    boxes = [standing_box(c, x, z, yaw, height, pitch) for c, x, z, yaw in SCENE]
    est = estimate_ground(boxes, [c for c, *_ in SCENE], K, H)
    assert est is not None
    van = standing_height(standing_box("van", 2.0, 20.0, 0.0, height, pitch), K, est, H)
    near = standing_height(standing_box("car", -2.0, 12.0, 0.2, height, pitch), K, est, H)
    far = standing_height(standing_box("car", 1.0, 50.0, 0.2, height, pitch), K, est, H)
    assert van is not None and near is not None and far is not None
    assert van[0] == pytest.approx(ALL_PRIORS["van"][1], rel=0.1)
    assert near[0] == pytest.approx(ALL_PRIORS["car"][1], rel=0.1)
    assert far[0] == pytest.approx(ALL_PRIORS["car"][1], rel=0.15)
    assert 0.0 < near[1] < far[1]  # a far box's bottom lies nearer the horizon
    cut = standing_box("car", -2.0, 4.0, 0.2, height, pitch)
    assert cut[3] >= H and standing_height(cut, K, est, H) is None
    above = standing_box("car", 1.0, 30.0, 0.2, height, pitch, lift=3.0)  # on a bridge
    assert standing_height(above, K, est, H) is None
