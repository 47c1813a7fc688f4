"""llmi3d-7b on paper: parameters, memory, FLOPs, step time and throughput (docs/SCALING.md).

Every number is computed from the code that builds the model, never typed in: the network is
built on the meta device (no memory) by the same loader code that reads a LLaVA-1.5-7B folder
(model/loaders), parameters are counted per part, FLOPs are counted by `FlopCounterMode` on a
meta forward/backward, and activation memory is the size of the tensors autograd saves
(`saved_tensors_hooks`) in bfloat16. `python -m model.training.scaling` prints the tables that
docs/SCALING.md embeds; tests/model/test_scaling.py checks they are the same.

What is assumed, not measured (the GPU specs and the utilisation) is in `GPUS` and `MFU`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.autograd.graph import saved_tensors_hooks
from torch.utils.flop_counter import FlopCounterMode

from model.loaders import clip, llama, llava
from model.network.config import LLMI3DConfig
from model.network.decoder import Decoder
from model.network.llmi3d import LLMI3D

# config.json of llava-hf/llava-1.5-7b-hf (CLIP ViT-L/14-336 + Vicuna-7B), with the defaults
# transformers fills in; its tokenizer has 32002 tokens, the embedding 32064 rows.
LLAVA_15_7B: dict[str, Any] = {
    "model_type": "llava",
    "vision_feature_layer": -2,
    "vision_feature_select_strategy": "default",
    "projector_hidden_act": "gelu",
    "vision_config": {
        **llava.CLIP_VISION_DEFAULTS,
        "hidden_size": 1024,
        "intermediate_size": 4096,
        "num_hidden_layers": 24,
        "num_attention_heads": 16,
        "image_size": 336,
        "patch_size": 14,
    },
    "text_config": {
        **llava.LLAMA_DEFAULTS,
        "vocab_size": 32064,
        "max_position_embeddings": 4096,
        "rms_norm_eps": 1e-5,
    },
}
# A caption prompt in LLaMA tokens: <bos>, 576 image slots, "USER: ... ASSISTANT:" around a
# ~20-token caption, <pos> <query>. An assumption about the data, stated once here.
PROMPT_TOKENS = 32
GPUS: dict[str, dict[str, float]] = {  # dense bf16 tensor peak, HBM bandwidth, memory
    "A100-80GB": {"tflops": 312.0, "tb_per_s": 2.039, "gib": 80.0},
    "H100-SXM": {"tflops": 989.0, "tb_per_s": 3.35, "gib": 80.0},
}
MFU = {"train": 0.35, "serve": 0.5}  # assumed model-FLOPs utilisation (typical for LoRA / prefill)
ADAM_BYTES = 4 + 4 + 8  # float32 master weight, gradient, two AdamW moments
GIB = 2**30


class _VocabOnly:
    """The slice of a tokenizer LLMI3D's constructor reads."""

    def __init__(self, vocab_size: int) -> None:
        self.vocab_size = vocab_size


def paper_model() -> LLMI3D:
    """llmi3d-7b as `build_model` makes it from LLaVA-1.5-7B + ConvNeXt-L, on the meta device."""
    spec = LLAVA_15_7B
    vocab = int(spec["text_config"]["vocab_size"])
    base = LLMI3DConfig.from_name("llmi3d-7b")
    config = base.replace(**llava.llmi3d_fields(spec, vocab))
    with torch.device("meta"):
        tower = clip.tower_from_config(spec["vision_config"], spec["vision_feature_layer"], "spec")
        kwargs = llama.decoder_kwargs_from_config(
            spec["text_config"],
            vocab_size=vocab,
            max_seq_len=config.max_seq_len,
            lora_rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
            lora_targets=config.lora_targets,
        )
        model = LLMI3D(config, _VocabOnly(vocab), vit=tower, decoder=Decoder(**kwargs))  # type: ignore[arg-type]
    return model


PARTS = {  # docs name -> parameter name prefix (LoRA counted apart from the LLM)
    "CLIP ViT-L/14-336 (LR branch, 23 of 24 layers)": "encoder.vit.",
    "ConvNeXt-L (HR branch)": "encoder.convnext.",
    "fusion: Conv_spatial, Conv_rgb, Conv_depth, SECBA": "encoder.",
    "projector (2-layer MLP)": "projector.",
    "LLM (LLaMA-7B / Vicuna-7B)": "decoder.",
    "3D heads": "heads.",
    "3D Query": "query_embedding",
}


def parameter_counts(model: LLMI3D) -> dict[str, int]:
    counts = dict.fromkeys([*PARTS, "LoRA r64 on q, k, v, o"], 0)
    for name, p in model.named_parameters():
        if name.rpartition(".")[2] in ("lora_A", "lora_B"):
            counts["LoRA r64 on q, k, v, o"] += p.numel()
            continue
        part = next(k for k, prefix in PARTS.items() if name.startswith(prefix))
        counts[part] += p.numel()
    return counts


@dataclass
class Costs:
    """Per sample (one image + caption prompt), from meta forwards/backwards in bfloat16."""

    seq_len: int
    fwd_flops_vision: float  # CLIP + ConvNeXt + fusion + projector forward
    fwd_flops_llm: float  # LLM forward over seq_len tokens
    train_flops: float  # forward + backward: frozen backbones get no backward, the LLM does (LoRA)
    recompute_flops: float  # the extra LLM forward of gradient checkpointing
    saved_bytes: float  # activations autograd keeps for backward (LLM + fusion)
    saved_bytes_ckpt: float  # with every LLM block recomputed: block inputs + one block's
    frozen_params: int
    trainable_params: int


def _llm_pass(model: LLMI3D, x: torch.Tensor) -> torch.Tensor:
    """The LLM's blocks over input embeddings x (1, T, C), as `Decoder.forward` runs them
    (called directly: its input checks read values, which meta tensors do not have)."""
    from model.network.decoder import rope_cos_sin

    dec = model.decoder
    T = x.shape[1]
    positions = torch.arange(T, device=x.device)[None]  # (1, T)
    cos, sin = rope_cos_sin(positions, dec.head_dim, dec.rope_base, x.dtype)  # (1, 1, T, hs)
    mask = torch.ones(1, 1, T, T, dtype=torch.bool, device=x.device).tril()  # (1, 1, T, T)
    empty = x.new_zeros(1, dec.n_kv_head, 0, dec.head_dim)  # no cache
    for block in dec.blocks:
        x = block(x, cos, sin, mask, empty, empty)[0]  # (1, T, C)
    return dec.norm_f(x)


def _saved_bytes(model: nn.Module, fn: Any) -> float:
    """Bytes of the activations autograd saves while `fn` runs (weights it saves are not new)."""
    weights = {id(p) for p in model.parameters()}
    total = 0.0

    def pack(t: torch.Tensor) -> torch.Tensor:
        nonlocal total
        base = t._base if t._base is not None else t
        if id(base) not in weights:
            total += t.numel() * t.element_size()
        return t

    with saved_tensors_hooks(pack, lambda t: t):
        fn()
    return total


def _flops(fn: Any) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def costs(model: LLMI3D | None = None) -> Costs:
    model = (model or paper_model()).to(torch.bfloat16)
    c = model.config
    seq = 1 + c.n_img_tokens + PROMPT_TOKENS + 2
    hr = torch.empty(1, 3, c.hr_size, c.hr_size, device="meta", dtype=torch.bfloat16)
    lr = torch.empty(1, 3, c.lr_size, c.lr_size, device="meta", dtype=torch.bfloat16)
    x = torch.empty(1, seq, c.n_embd, device="meta", dtype=torch.bfloat16, requires_grad=True)

    def vision() -> torch.Tensor:
        return model.projector(model.encoder.forward_features(hr, lr)[0])  # (1, N, C)

    fwd_vision = _flops(vision)
    fwd_llm = _flops(lambda: _llm_pass(model, x))
    train = _flops(lambda: vision().sum().backward()) + _flops(
        lambda: _llm_pass(model, x).sum().backward()
    )
    saved_vision = _saved_bytes(model, vision)
    saved_llm = _saved_bytes(model, lambda: _llm_pass(model, x))
    block_input = seq * c.n_embd * 2  # bf16
    return Costs(
        seq_len=seq,
        fwd_flops_vision=fwd_vision,
        fwd_flops_llm=fwd_llm,
        train_flops=train,
        recompute_flops=fwd_llm,
        saved_bytes=saved_vision + saved_llm,
        saved_bytes_ckpt=saved_vision + c.n_layer * block_input + saved_llm / c.n_layer,
        frozen_params=sum(p.numel() for p in model.parameters() if not p.requires_grad),
        trainable_params=sum(p.numel() for p in model.parameters() if p.requires_grad),
    )


BATCH_PER_GPU = 4  # the per-GPU batch the memory and step-time rows are shown at
RESERVED = 0.1  # share of GPU memory left for the allocator, CUDA context, fragmentation


def memory_rows(c: Costs, world: int = 2) -> list[dict[str, Any]]:
    """GiB per GPU: DDP replicates everything; FSDP shards weights, grads and AdamW over world."""
    rows = []
    for strategy, shards in (("DDP", 1), (f"FSDP ×{world}", world)):
        static = (2.0 * c.frozen_params + ADAM_BYTES * c.trainable_params) / shards / GIB
        for ckpt in (False, True):
            act = (c.saved_bytes_ckpt if ckpt else c.saved_bytes) / GIB
            usable = GPUS["A100-80GB"]["gib"] * (1 - RESERVED)
            rows.append(
                {
                    "strategy": strategy,
                    "grad_checkpointing": ckpt,
                    "static_gib": static,
                    "activations_gib_per_sample": act,
                    "total_gib": static + BATCH_PER_GPU * act,
                    "max_batch_80gib": max(0, math.floor((usable - static) / act)),
                }
            )
    return rows


def time_rows(c: Costs) -> list[dict[str, Any]]:
    rows = []
    weight_bytes = 2.0 * (c.frozen_params + c.trainable_params)  # served in bf16
    for gpu, spec in GPUS.items():
        peak = spec["tflops"] * 1e12
        step = BATCH_PER_GPU * c.train_flops / (peak * MFU["train"])
        step_ckpt = BATCH_PER_GPU * (c.train_flops + c.recompute_flops) / (peak * MFU["train"])
        prefill = c.fwd_flops_vision + c.fwd_flops_llm
        rows.append(
            {
                "gpu": gpu,
                "step_s": step,
                "step_s_ckpt": step_ckpt,
                "ground_images_per_s": peak * MFU["serve"] / prefill,
                "ground_images_per_s_bandwidth_batch8": 8 * spec["tb_per_s"] * 1e12 / weight_bytes,
                "decode_tokens_per_s_batch1": spec["tb_per_s"] * 1e12 / weight_bytes,
            }
        )
    return rows


def render() -> str:
    """The Markdown tables docs/SCALING.md embeds between its sizing markers."""
    model = paper_model()
    counts = parameter_counts(model)
    c = costs(model)
    cfg = model.config
    trainable_parts = {"lora", "encoder_fusion", "projector", "heads", "query"}
    assert set(cfg.trainable) == trainable_parts, cfg.trainable
    lines = ["| part | parameters | trains |", "|---|---:|---|"]
    frozen = ("encoder.vit.", "encoder.convnext.", "decoder.")
    for part, n in counts.items():
        trains = "LoRA" in part or PARTS.get(part, "") not in frozen
        lines.append(f"| {part} | {n / 1e6:,.1f} M | {'yes' if trains else 'frozen'} |")
    total = sum(counts.values())
    lines += [
        f"| **total** | **{total / 1e6:,.1f} M** | |",
        f"| **trainable** | **{c.trainable_params / 1e6:,.1f} M** "
        f"({100 * c.trainable_params / total:.2f} %) | |",
        "",
        "| tokens per image | count |",
        "|---|---:|",
        f"| LR image slots in the LLM ((336 / 14)²) | {cfg.n_img_tokens} |",
        f"| HR cells SECBA attends to ((768 / 32)²) | {cfg.hr_grid**2} |",
        f"| LLM sequence of a caption prompt (slots + {PROMPT_TOKENS} text + 3) | {c.seq_len} |",
        "",
        f"Per sample: forward {c.fwd_flops_vision / 1e12:.2f} TFLOP vision + fusion + "
        f"projector, {c.fwd_flops_llm / 1e12:.2f} TFLOP LLM; training (forward + backward) "
        f"{c.train_flops / 1e12:.2f} TFLOP, {c.recompute_flops / 1e12:.2f} TFLOP more with "
        "gradient checkpointing.",
        "",
        f"| memory per GPU (GiB), bf16 | weights + grads + AdamW | activations / sample "
        f"| total at batch {BATCH_PER_GPU} | max batch in 80 GiB |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in memory_rows(c):
        name = f"{r['strategy']}{', grad checkpointing' if r['grad_checkpointing'] else ''}"
        lines.append(
            f"| {name} | {r['static_gib']:.1f} | {r['activations_gib_per_sample']:.2f} "
            f"| {r['total_gib']:.1f} | {r['max_batch_80gib']} |"
        )
    lines += [
        "",
        f"| GPU | train step, batch {BATCH_PER_GPU}/GPU | with grad ckpt | /ground images/s "
        "(compute) | /ground images/s (weight reads, batch 8) | VQA tokens/s, batch 1 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in time_rows(c):
        lines.append(
            f"| {r['gpu']} | {r['step_s']:.2f} s | {r['step_s_ckpt']:.2f} s "
            f"| {r['ground_images_per_s']:.0f} | {r['ground_images_per_s_bandwidth_batch8']:.0f} "
            f"| {r['decode_tokens_per_s_batch1']:.0f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(render())
