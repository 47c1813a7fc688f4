"""bench/prompt_gain.py: the paired gain of a visual prompt over the caption alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.prompt_gain import compare, paired_gain


def test_paired_gain_counts_the_discordant_objects() -> None:
    caption = np.array([0.3, 0.1, 0.6, 0.2, 0.0])
    box = np.array([0.3, 0.4, 0.2, 0.5, 0.0])
    g = paired_gain(caption, box, 0.25)
    assert (g["better"], g["worse"]) == (2, 1)  # objects 1 and 3 gained, object 2 lost
    assert g["gain"] == pytest.approx(1 / 5)
    assert g["mcnemar_z"] == pytest.approx(1 / math.sqrt(3))
    diff = np.array([0, 1, -1, 1, 0])
    assert g["se"] == pytest.approx(diff.std(ddof=1) / math.sqrt(5))
    # Acc@t is strictly above t, as in llmi3d eval
    assert paired_gain(np.array([0.25]), np.array([0.2500001]), 0.25)["better"] == 1


def test_compare_scores_each_prompt_against_the_caption() -> None:
    rng = np.random.default_rng(0)
    ious = {"caption": rng.uniform(0, 1, 50), "box": rng.uniform(0, 1, 50)}
    out = compare(ious)
    assert out["n"] == 50
    gains = out["gain_over_caption"]
    assert set(gains) == {"box"}
    acc = out["accuracy"]
    assert gains["box"]["Acc@0.5"]["gain"] == pytest.approx(
        acc["box"]["Acc@0.5"] - acc["caption"]["Acc@0.5"]
    )
