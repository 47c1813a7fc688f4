"""LoRA adapters: identity at init, merge/unmerge, what trains, argument checks."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.network.decoder import Decoder
from model.network.lora import (
    LoRALinear,
    apply_lora,
    lora_parameters,
    mark_only_lora_trainable,
    merge_lora,
    unmerge_lora,
)


def tiny_decoder(**kw) -> Decoder:
    torch.manual_seed(0)
    args = {"vocab_size": 263, "n_layer": 2, "n_head": 4, "n_embd": 32, "max_seq_len": 32}
    return Decoder(**{**args, **kw}).eval()


def forward(dec: Decoder, ids: torch.Tensor) -> torch.Tensor:
    T = ids.shape[1]
    hidden, _ = dec(dec.embed(ids), torch.arange(T)[None], torch.ones(1, T, dtype=torch.bool))
    return dec.logits(hidden)


def randomise_lora(module: nn.Module) -> None:
    with torch.no_grad():
        for p in lora_parameters(module):
            p.normal_(0, 0.1)


IDS = torch.tensor([list(b"lora test")])


def test_adapted_decoder_equals_base_at_init() -> None:
    base = tiny_decoder()
    adapted = tiny_decoder(lora_rank=4, lora_targets=("q", "k", "v", "o", "gate", "up", "down"))
    missing, unexpected = adapted.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and all("lora_" in k for k in missing)
    with torch.no_grad():
        torch.testing.assert_close(forward(adapted, IDS), forward(base, IDS), atol=1e-6, rtol=0)
        randomise_lora(adapted)  # twin: a non-zero update changes the output
        assert (forward(adapted, IDS) - forward(base, IDS)).abs().max() > 1e-3


def test_merged_equals_unmerged_and_merge_is_idempotent() -> None:
    dec = tiny_decoder(lora_rank=4, lora_alpha=8.0)
    randomise_lora(dec)
    q = dec.blocks[0].attn.q
    assert isinstance(q, LoRALinear)
    w0 = q.weight.detach().clone()
    with torch.no_grad():
        before = forward(dec, IDS)
        assert merge_lora(dec) == 8  # q, k, v, proj in two blocks
        merged = forward(dec, IDS)
        merge_lora(dec)  # again: no double update
        torch.testing.assert_close(forward(dec, IDS), merged, atol=0, rtol=0)
        torch.testing.assert_close(merged, before, atol=1e-5, rtol=0)
        expected = w0 + (8.0 / 4) * q.lora_B @ q.lora_A
        torch.testing.assert_close(q.weight, expected, atol=1e-6, rtol=0)
        unmerge_lora(dec)
        torch.testing.assert_close(q.weight, w0, atol=1e-6, rtol=0)
        torch.testing.assert_close(forward(dec, IDS), before, atol=1e-5, rtol=0)


def test_merged_state_reloads_as_merged() -> None:
    dec = tiny_decoder(lora_rank=2)
    randomise_lora(dec)
    merge_lora(dec)
    fresh = tiny_decoder(lora_rank=2)
    fresh.load_state_dict(dec.state_dict())
    assert fresh.blocks[1].attn.v.merged
    with torch.no_grad():
        torch.testing.assert_close(forward(fresh, IDS), forward(dec, IDS), atol=1e-6, rtol=0)


def test_only_lora_params_get_gradients() -> None:
    dec = tiny_decoder(lora_rank=4).train()
    names = mark_only_lora_trainable(dec, also_trainable=["norm_f"])
    assert names and all("lora_" in n or n.startswith("norm_f") for n in names)
    assert "norm_f.weight" in names
    forward(dec, IDS).square().mean().backward()
    for name, p in dec.named_parameters():
        if name in names:
            assert p.grad is not None, name
        else:
            assert p.grad is None, name
    assert any(p.grad.abs().sum() > 0 for p in lora_parameters(dec) if p.grad is not None)


def test_mark_only_lora_trainable_refuses_a_bare_string() -> None:
    with pytest.raises(ValueError, match="iterable of names"):
        mark_only_lora_trainable(tiny_decoder(lora_rank=2), also_trainable="heads")


def test_lora_linear_dropout_only_in_training() -> None:
    torch.manual_seed(0)
    layer = LoRALinear(nn.Linear(8, 8), rank=2, dropout=0.5)
    randomise_lora(layer)
    x = torch.randn(4, 8)
    layer.eval()
    torch.testing.assert_close(layer(x), layer(x))
    layer.train()
    assert not torch.allclose(layer(x), layer(x))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"rank": 0}, "rank"),
        ({"rank": 2.5}, "rank"),
        ({"rank": True}, "rank"),
        ({"rank": 2, "alpha": 0.0}, "alpha"),
        ({"rank": 2, "alpha": float("nan")}, "alpha"),
        ({"rank": 2, "dropout": 1.0}, "dropout"),
    ],
)
def test_lora_argument_validation(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LoRALinear(nn.Linear(8, 8), **kw)


def test_apply_lora_replaces_by_name_and_refuses_no_match() -> None:
    net = nn.Sequential()
    net.add_module("q", nn.Linear(4, 4))
    net.add_module("head", nn.Linear(4, 2))
    assert apply_lora(net, ["q"], rank=2) == ["q"]
    assert isinstance(net.q, LoRALinear) and isinstance(net.head, nn.Linear)
    assert not net.q.weight.requires_grad and net.q.lora_A.requires_grad
    with pytest.raises(ValueError, match=r"no nn\.Linear"):
        apply_lora(net, ["missing"], rank=2)
    with pytest.raises(ValueError, match="LoRALinear wraps"):
        LoRALinear(nn.Conv1d(1, 1, 1), rank=1)  # type: ignore[arg-type]
