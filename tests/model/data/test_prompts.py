"""Prompts: unique captions, VQA by world knowledge, box / point visual prompts."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.prompts import (
    INTENTS,
    Reference,
    dataset_samples,
    describe,
    make_sample,
    parse_caption,
    resolve,
    resolve_caption,
    sample_grounding,
)
from model.data.synthetic import generate_scene
from model.data.types import ObjectAnnotation, Scene


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [generate_scene(1000 + seed) for seed in range(80)]


def _obj(category, colour, u, z, size=(1.0, 1.0, 1.0)) -> ObjectAnnotation:
    return ObjectAnnotation(
        category=category,
        center=np.array([0.0, 0.0, z]),
        size=np.array(size),
        rotation=np.eye(3),
        bbox_2d=np.array([u - 10, 40.0, u + 10, 60.0]),
        center_2d=np.array([u, 50.0]),
        colour=colour,
    )


def _scene(*objects: ObjectAnnotation) -> Scene:
    return Scene(np.zeros((100, 200, 3), np.uint8), np.eye(3), list(objects))


def test_generated_captions_resolve_to_exactly_their_target(scenes):
    rng = np.random.default_rng(0)
    relations, described, total = set(), 0, 0
    for scene in scenes:
        for target, obj in enumerate(scene.objects):
            total += 1
            ref = describe(scene, target, rng)
            if ref is None:
                continue
            described += 1
            assert resolve_caption(ref.text, scene) == [target], ref.text
            assert obj.category in ref.text
            same = [o for o in scene.objects if o.category == obj.category]
            if len(same) == 1:  # minimal: the category alone already singles it out
                assert ref.text == f"the {obj.category}"
            else:
                assert ref.text != f"the {obj.category}"
            relations.add(ref.relation if ref.relation else ("colour" if ref.colour else "none"))
    assert described >= 0.9 * total
    assert {"none", "colour"} <= relations and len(relations) >= 4


def test_relations_pick_the_right_object():
    scene = _scene(
        _obj("chair", "red", 30, 5.0), _obj("chair", "red", 150, 5.0), _obj("lamp", "blue", 90, 8.0)
    )
    rng = np.random.default_rng(1)
    # Same colour, size and depth: only the side tells the two chairs apart.
    assert describe(scene, 0, rng).text == "the chair on the left"
    assert describe(scene, 1, rng).text == "the chair on the right"
    assert resolve(Reference("chair", relation="left"), scene.objects) == [0]
    assert resolve(Reference("chair", relation="right"), scene.objects) == [1]
    assert resolve_caption("the chair on the right", scene) == [1]
    far = _scene(
        _obj("box", "red", 50, 3.0), _obj("box", "red", 52, 9.0), _obj("bed", "red", 51, 6.0)
    )
    assert resolve_caption("the nearest box", far) == [0]
    assert resolve_caption("the box behind the bed", far) == [1]
    assert resolve_caption("the red box in front of the bed", far) == [0]
    assert describe(far, 1, rng).relation in ("farthest", "behind")


def test_indistinguishable_objects_get_no_caption_but_a_visual_prompt():
    twin = _scene(_obj("chair", "red", 100, 5.0), _obj("chair", "red", 101, 5.05))
    rng = np.random.default_rng(2)
    assert describe(twin, 0, rng) is None
    assert make_sample(twin, 0, "caption", rng) is None
    assert make_sample(twin, 0, "vqa", rng) is None
    boxed = make_sample(twin, 0, "box", rng)
    assert boxed.text == "the chair" and boxed.meta["unique"] == "False"


def test_parse_caption_round_trips_and_rejects_garbage():
    cats, cols = ["chair", "traffic cone"], ["red"]
    for ref in (
        Reference("chair"),
        Reference("traffic cone", "red", "leftmost"),
        Reference("chair", "red", "right"),
        Reference("chair", None, "in_front", "traffic cone"),
    ):
        assert parse_caption(ref.text, cats, cols) == ref
    for bad in ("a red chair", "the chair next to the lamp", "the blue chair", ""):
        with pytest.raises(ValueError, match="does not parse"):
            parse_caption(bad, cats, cols)


def test_describe_rejects_bad_target(scenes):
    with pytest.raises(ValueError, match="out of range"):
        describe(scenes[0], len(scenes[0].objects), np.random.default_rng(0))


def test_vqa_answers_name_an_object_that_serves_the_intent(scenes):
    rng = np.random.default_rng(3)
    asked = 0
    questions = {q: it for it in INTENTS for q in it.questions}
    for scene in scenes:
        for target, obj in enumerate(scene.objects):
            sample = make_sample(scene, target, "vqa", rng)
            if sample is None:
                continue
            asked += 1
            intent = questions[sample.text]
            assert obj.category in intent.categories and sample.meta["intent"] == intent.name
            assert obj.category in sample.answer
            assert resolve_caption(sample.answer, scene) == [target]
    assert asked > 100


def test_vqa_with_two_candidates_disambiguates_or_skips():
    scene = _scene(_obj("chair", "red", 30, 4.0), _obj("sofa", "blue", 150, 6.0))
    rng = np.random.default_rng(4)
    sample = make_sample(scene, 0, "vqa", rng)
    assert sample.meta["intent"] == "sit" and sample.answer == "the chair"
    two_chairs = _scene(_obj("chair", "red", 30, 4.0), _obj("chair", "blue", 150, 4.0))
    sample = make_sample(two_chairs, 1, "vqa", rng)
    assert sample.answer in ("the blue chair", "the chair on the right")
    nothing = _scene(_obj("thing", None, 30, 4.0))
    assert make_sample(nothing, 0, "vqa", rng) is None  # no intent knows a "thing"


def test_box_and_point_prompts_lie_on_the_target(scenes):
    rng = np.random.default_rng(5)
    for scene in scenes[:40]:
        h, w = scene.image.shape[:2]
        for target, obj in enumerate(scene.objects):
            box = make_sample(scene, target, "box", rng).box_2d
            x1, y1, x2, y2 = box
            assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
            bx1, by1, bx2, by2 = obj.bbox_2d
            inter = max(0, min(x2, bx2) - max(x1, bx1)) * max(0, min(y2, by2) - max(y1, by1))
            union = (x2 - x1) * (y2 - y1) + (bx2 - bx1) * (by2 - by1) - inter
            assert inter / union > 0.75
            sample = make_sample(scene, target, "point", rng)
            if obj.visible_fraction == 0:
                assert sample is None
                continue
            px, py = sample.point_2d
            assert 0 <= px < w and 0 <= py < h
            assert scene.instance_mask[int(py), int(px)] == target + 1


def test_point_without_mask_falls_back_to_the_box():
    scene = _scene(_obj("car", None, 100, 10.0))
    sample = make_sample(scene, 0, "point", np.random.default_rng(0))
    assert sample.point_2d == (100.0, 50.0)


def test_make_sample_rejects_bad_kind_and_target(scenes):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="kind"):
        make_sample(scenes[0], 0, "draw", rng)
    with pytest.raises(ValueError, match="target"):
        make_sample(scenes[0], -1, "box", rng)


def test_sampling_is_deterministic_given_a_generator(scenes):
    for scene in scenes[:10]:
        a = sample_grounding(scene, np.random.default_rng(9))
        b = sample_grounding(scene, np.random.default_rng(9))
        assert (a.target, a.kind, a.text, a.box_2d, a.point_2d, a.answer) == (
            b.target,
            b.kind,
            b.text,
            b.box_2d,
            b.point_2d,
            b.answer,
        )
    kinds = {sample_grounding(s, np.random.default_rng(i)).kind for i, s in enumerate(scenes)}
    assert kinds == {"caption", "box", "point", "vqa"}


def test_sample_grounding_rejects_empty_kinds(scenes):
    with pytest.raises(ValueError, match="kinds"):
        sample_grounding(scenes[0], np.random.default_rng(0), kinds=())


def test_dataset_samples_use_caption_else_category():
    a, b = _obj("Car", None, 50, 10.0), _obj("Cyclist", None, 150, 20.0)
    a.caption = "the white car on the left"
    samples = dataset_samples([_scene(a, b)])
    assert [(s.kind, s.target, s.text) for s in samples] == [
        ("caption", 0, "the white car on the left"),
        ("caption", 1, "cyclist"),
    ]
    assert dataset_samples([]) == []
