"""docs/SCALING.md's numbers are what model/training/scaling.py computes from the config and loader
code,
and those agree with LLaMA-7B / CLIP-L / LoRA parameter formulas written out independently."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.network.config import LLMI3DConfig
from model.training import scaling

DOC = Path(__file__).resolve().parents[2] / "docs" / "SCALING.md"


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return scaling.paper_model()


def test_scaling_doc_embeds_what_the_code_computes() -> None:
    text = DOC.read_text()
    begin, end = "<!-- sizing:begin -->\n", "<!-- sizing:end -->"
    embedded = text[text.index(begin) + len(begin) : text.index(end)]
    assert embedded == scaling.render(), (
        "docs/SCALING.md is stale: rerun python -m model.training.scaling"
    )


def test_parameter_counts_match_the_architecture_formulas(model) -> None:  # type: ignore[no-untyped-def]
    counts = scaling.parameter_counts(model)
    text = scaling.LLAVA_15_7B["text_config"]
    C, H, L, V = text["hidden_size"], text["intermediate_size"], text["num_hidden_layers"], 32064
    llama = 2 * V * C + L * (4 * C * C + 3 * C * H + 2 * C) + C  # embed, head, blocks, final norm
    assert counts["LLM (LLaMA-7B / Vicuna-7B)"] == llama
    config = LLMI3DConfig.from_name("llmi3d-7b")
    r = config.lora_rank
    assert (r, config.lora_alpha, config.lora_targets) == (64, 16.0, ("q", "k", "v", "o"))
    assert counts["LoRA r64 on q, k, v, o"] == L * 4 * r * (C + C)
    vis = scaling.LLAVA_15_7B["vision_config"]
    D, Iv, p, S = vis["hidden_size"], vis["intermediate_size"], vis["patch_size"], vis["image_size"]
    layer = 4 * (D * D + D) + 2 * D * Iv + Iv + D + 4 * D  # q k v o, fc1 fc2, two LayerNorms
    clip = 3 * D * p * p + D + ((S // p) ** 2 + 1) * D + 2 * D + 23 * layer
    assert counts["CLIP ViT-L/14-336 (LR branch, 23 of 24 layers)"] == clip
    assert counts["3D Query"] == C
    assert counts["projector (2-layer MLP)"] == (D * C + C) + (C * C + C)


def test_trainable_parameters_are_the_configs_parts(model) -> None:  # type: ignore[no-untyped-def]
    counts = scaling.parameter_counts(model)
    c = scaling.costs(model)
    frozen = ("CLIP", "ConvNeXt", "LLM")
    assert c.trainable_params == sum(n for k, n in counts.items() if not k.startswith(frozen))
    assert c.frozen_params + c.trainable_params == sum(counts.values())
    # Training FLOPs: the LLM's forward and its activation backward (frozen weights) dominate.
    assert (
        2.0 * c.fwd_flops_llm < c.train_flops < 2.0 * (c.fwd_flops_llm + c.fwd_flops_vision) * 1.1
    )
    rows = scaling.memory_rows(c)
    ddp, ddp_ckpt, fsdp, _ = rows
    assert fsdp["static_gib"] == pytest.approx(ddp["static_gib"] / 2)
    assert ddp_ckpt["activations_gib_per_sample"] < ddp["activations_gib_per_sample"] / 10
