"""The ablation rounds (bench/ablations.py): every run is a valid, distinct configuration."""

from __future__ import annotations

import pytest

from bench import ablations
from model.network.config import LLMI3DConfig


@pytest.mark.parametrize("name", sorted(ablations.ROUNDS))
def test_every_run_of_a_round_builds_a_distinct_config(name: str) -> None:
    round_ = ablations.ROUNDS[name]
    configs = {}
    for run in round_.runs:
        config = LLMI3DConfig.from_name("tiny", **ablations.run_overrides(round_, run))
        assert run.train in ablations.DATASETS
        assert set(run.evals) <= set(ablations.DATASETS)
        configs[(run.name, run.train)] = config
    names = [run.name for run in round_.runs]
    assert len(set(names)) == len(names)
    # Runs on one training set differ from each other in their config, or they measure nothing.
    by_train: dict[str, list[LLMI3DConfig]] = {}
    for (_, train), config in configs.items():
        by_train.setdefault(train, []).append(config)
    for group in by_train.values():
        assert len({repr(c) for c in group}) == len(group)


def test_dense_round_keeps_the_shipped_decoding_except_where_it_asks() -> None:
    round_ = ablations.ROUNDS["dense"]
    by_name = {run.name: run for run in round_.runs}
    full = LLMI3DConfig.from_name("tiny", **ablations.run_overrides(round_, by_name["full"]))
    assert full.dense_heads and full.dense_assign == "box" and full.rotation_flip_symmetric
    text3d = ablations.run_overrides(round_, by_name["text3d"])
    assert text3d["box_decoding"] == "text" and text3d["dense_heads"] is False
    assert round_.work != ablations.ROUNDS["paper"].work
    assert round_.results != ablations.ROUNDS["paper"].results


def test_results_of_every_seed_are_found_and_reported(tmp_path) -> None:
    import dataclasses
    import json

    round_ = dataclasses.replace(
        ablations.ROUNDS["dense"], work=tmp_path, results=tmp_path / "out.json"
    )
    full = next(r for r in round_.runs if r.name == "full")
    assert ablations.run_dir(round_, full, 0) == tmp_path / "full"
    assert ablations.run_dir(round_, full, 2) == tmp_path / "full.seed2"
    metrics = {"n": 10, "Acc@0.25": 0.5, "Acc@0.25_se": 0.1, "Acc@0.5": 0.1, "Acc@0.5_se": 0.05}
    metrics |= {"mean_iou": 0.3, "latency_ms_per_box": 1.0, "RotationError": 12.34}
    for name in ("full", "full.seed2", "focal_virtual+height.seed1"):
        (tmp_path / name).mkdir()
        result = {"steps": 5, "evals": {"eval_vary": metrics}}
        (tmp_path / name / "result.json").write_text(json.dumps(result))
    assert list(ablations._load_results(round_)["runs"]) == [
        "full",
        "full.seed2",
        "focal_virtual+height.seed1",
    ]
    table = ablations.report(round_)
    assert "| full.seed2 | 5 | eval_vary | 10 | 0.500 ± 0.100 |" in table
    assert "| 12.3 |" in table  # the rotation error column
    assert "focal_virtual.seed" not in table  # a run's seeds are not another run's
    assert json.loads(round_.results.read_text())["runs"]["full.seed2"]["steps"] == 5
    # two seeds of "full" (Acc@0.25 0.5 both): a summary row; one seed of focal: none
    assert "| full | eval_vary | 2 | 0.500 ± 0.000 | 0.300 | — | 12.3 |" in table
    assert "| focal_virtual+height | eval_vary | 1 |" not in table


def test_seed_summary_is_the_mean_and_sd_over_seeds() -> None:
    def result(acc: float) -> dict:
        return {"evals": {"eval_vary": {"Acc@0.25": acc, "mean_iou": acc / 2}}}

    lines = ablations.seed_summary({"a": result(0.1), "a.seed1": result(0.2), "b": result(0.3)})
    rows = [line for line in lines if line.startswith("| a |")]
    assert rows == ["| a | eval_vary | 2 | 0.150 ± 0.071 | 0.075 | — | — |"]
    assert not any(line.startswith("| b |") for line in lines)


def test_footprints_split_the_categories_by_their_yaw_ambiguity() -> None:
    assert not ablations.square_footprint("car") and not ablations.square_footprint("bed")
    assert ablations.square_footprint("chair") and ablations.square_footprint("box")
    split = ablations.footprint_rotation_error(
        {
            "car": {"n": 3, "RotationError": 10.0},
            "sofa": {"n": 1, "RotationError": 30.0},
            "chair": {"n": 2, "RotationError": 45.0},
        }
    )
    assert split == {"elongated": 15.0, "n_elongated": 4, "square": 45.0, "n_square": 2}
