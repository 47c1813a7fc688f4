"""Tiny random checkpoints in standard layouts, written with `transformers` (a test dependency).

`tiny_llava_folder`: a LlavaForConditionalGeneration (CLIP 32 px / patch 8 → 16 tokens, 3 layers;
LLaMA 2 layers, GQA) saved in shards with a word-level tokenizer, shaped to fit the `tiny`
config. `tiny_convnext_folder`: a ConvNextModel with the tiny config's dims (16, 32), depths (1, 2).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest
import torch

HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None
needs_transformers = pytest.mark.skipif(
    not HAS_TRANSFORMERS, reason="needs the optional transformers package (llmi3d[hf])"
)

WORDS = [
    "the",
    "a",
    "red",
    "blue",
    "car",
    "chair",
    "table",
    "lamp",
    "left",
    "right",
    "near",
    "far",
    "what",
    "is",
    "where",
    "how",
    "big",
    "small",
]
BASE_TOKENS = ["<unk>", "<s>", "</s>", "<image>", *WORDS]
IMAGE_TOKEN = 3


def save_tokenizer(folder: Path) -> None:
    from tokenizers import Tokenizer as RawTokenizer
    from tokenizers import models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {t: i for i, t in enumerate(BASE_TOKENS)}
    raw = RawTokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    raw.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=raw,
        bos_token="<s>",
        eos_token="</s>",
        unk_token="<unk>",
        additional_special_tokens=["<image>"],
    )
    fast.save_pretrained(folder)


def tiny_llava_config(**edits: Any) -> Any:
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig

    vision = CLIPVisionConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=3,
        num_attention_heads=4,
        image_size=32,
        patch_size=8,
        projection_dim=16,
    )
    text = LlamaConfig(
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        vocab_size=len(BASE_TOKENS),
        max_position_embeddings=2304,
        rms_norm_eps=1e-5,
        bos_token_id=1,
        eos_token_id=2,
    )
    return LlavaConfig(
        vision_config=vision, text_config=text, image_token_index=IMAGE_TOKEN, **edits
    )


def tiny_llava_folder(folder: Path, seed: int = 0) -> Path:
    from transformers import LlavaForConditionalGeneration

    torch.manual_seed(seed)
    model = LlavaForConditionalGeneration(tiny_llava_config()).eval()
    with torch.no_grad():  # random, not the near-identity init: every weight must matter
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    model.save_pretrained(folder, max_shard_size="200KB")
    save_tokenizer(folder)
    return folder


def tiny_convnext_folder(folder: Path, seed: int = 0) -> Path:
    from transformers import ConvNextConfig, ConvNextModel

    torch.manual_seed(seed)
    config = ConvNextConfig(
        hidden_sizes=[16, 32], depths=[1, 2], num_stages=2, layer_scale_init_value=0.5
    )
    model = ConvNextModel(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    model.save_pretrained(folder)
    return folder
