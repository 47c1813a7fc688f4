"""The ablation rounds (bench/ablations.py): every run is a valid, distinct configuration."""

from __future__ import annotations

import pytest

from bench import ablations
from model.config import LLMI3DConfig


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
