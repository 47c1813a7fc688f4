"""The LLM seam: padding/masking, KV cache, split/stack, causality, GQA, and that it can learn."""

from __future__ import annotations

import pytest
import torch

from model.network.decoder import Decoder, KVCache

V, C, MAX = 263, 32, 64


def make(seed: int = 0, **kw) -> Decoder:
    torch.manual_seed(seed)
    args = {"vocab_size": V, "n_layer": 2, "n_head": 4, "n_embd": C, "max_seq_len": MAX}
    return Decoder(**{**args, **kw}).eval()


def run_alone(dec: Decoder, ids: list[int]) -> torch.Tensor:
    x = dec.embed(torch.tensor([ids]))
    pos = torch.arange(len(ids))[None]
    hidden, _ = dec(x, pos, torch.ones(1, len(ids), dtype=torch.bool))
    return hidden[0]  # (T, C)


def padded_batch(prompts: list[list[int]], pad: int = 256):
    T = max(len(p) for p in prompts)
    ids = torch.tensor([p + [pad] * (T - len(p)) for p in prompts])
    key_mask = torch.tensor([[t < len(p) for t in range(T)] for p in prompts])
    positions = torch.arange(T).expand(len(prompts), T)
    return ids, positions, key_mask


PROMPTS = [list(b"a red car"), list(b"the chair on the left"), list(b"hi")]


@pytest.mark.parametrize("mlp", ["swiglu", "gelu"])
def test_right_padded_batch_matches_each_prompt_alone(mlp: str) -> None:
    dec = make(mlp=mlp)
    ids, positions, key_mask = padded_batch(PROMPTS)
    with torch.no_grad():
        hidden, cache = dec(dec.embed(ids), positions, key_mask)
        assert cache is None
        for i, p in enumerate(PROMPTS):
            alone = run_alone(dec, p)
            torch.testing.assert_close(hidden[i, : len(p)], alone, atol=1e-5, rtol=0)


def test_step_after_padded_prefill_needs_the_mask() -> None:
    # Right padding sits after each row's real tokens, so causality alone hides it during the
    # prefill; the next decoding step does see it, and only the key mask keeps it out.
    dec = make()
    ids, positions, key_mask = padded_batch(PROMPTS)
    short = len(PROMPTS[2])
    with torch.no_grad():
        _, cache = dec(dec.embed(ids), positions, key_mask, use_cache=True)
        assert cache is not None
        new = dec.embed(torch.tensor([[ord("!")]] * 3))
        step_pos = torch.tensor([[len(p)] for p in PROMPTS])
        step_mask = torch.cat([key_mask, torch.ones(3, 1, dtype=torch.bool)], dim=1)
        masked, _ = dec(new, step_pos, step_mask, cache)
        unmasked, _ = dec(new, step_pos, torch.ones_like(step_mask), cache)
        alone = run_alone(dec, [*PROMPTS[2], ord("!")])[-1]
    torch.testing.assert_close(masked[2, 0], alone, atol=1e-5, rtol=0)
    assert (unmasked[2, 0] - alone).abs().max() > 1e-3
    assert short < ids.shape[1]


def test_fully_padded_row_is_finite_and_does_not_change_others() -> None:
    dec = make()
    ids, positions, key_mask = padded_batch(PROMPTS[:2])
    key_mask[1] = False  # a row that is all padding
    with torch.no_grad():
        hidden, cache = dec(dec.embed(ids), positions, key_mask, use_cache=True)
    assert hidden.isfinite().all()
    torch.testing.assert_close(
        hidden[0, : len(PROMPTS[0])], run_alone(dec, PROMPTS[0]), atol=1e-5, rtol=0
    )
    assert cache is not None and cache.key_mask.sum().item() == len(PROMPTS[0])


def test_prefill_then_cached_steps_match_one_full_forward() -> None:
    dec = make(seed=1)
    seq = list(b"where is the lamp?")
    n_prefill = 7
    with torch.no_grad():
        full = run_alone(dec, seq)
        full_logits = dec.logits(full[None])[0]
        x = dec.embed(torch.tensor([seq[:n_prefill]]))
        hidden, cache = dec(
            x,
            torch.arange(n_prefill)[None],
            torch.ones(1, n_prefill, dtype=torch.bool),
            use_cache=True,
        )
        outs, logits = [hidden[0]], [dec.logits(hidden)[0]]
        for t in range(n_prefill, len(seq)):
            assert cache is not None and cache.length == t
            key_mask = torch.ones(1, t + 1, dtype=torch.bool)
            hidden, cache = dec(
                dec.embed(torch.tensor([[seq[t]]])), torch.tensor([[t]]), key_mask, cache
            )
            outs.append(hidden[0])
            logits.append(dec.logits(hidden)[0])
    torch.testing.assert_close(torch.cat(outs), full, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.cat(logits), full_logits, atol=1e-5, rtol=0)


def test_cached_step_with_wrong_mask_length_raises() -> None:
    dec = make()
    with torch.no_grad():
        _, cache = dec(
            dec.embed(torch.tensor([[1, 2, 3]])),
            torch.arange(3)[None],
            torch.ones(1, 3, dtype=torch.bool),
            use_cache=True,
        )
        with pytest.raises(ValueError, match="key_mask"):
            # mask must cover T_past + T = 4 keys, not just the new one
            dec(
                dec.embed(torch.tensor([[4]])),
                torch.tensor([[3]]),
                torch.ones(1, 1, dtype=torch.bool),
                cache,
            )


def step_alone(dec: Decoder, cache: KVCache, token: int, position: int) -> torch.Tensor:
    key_mask = torch.ones(1, cache.length + 1, dtype=torch.bool)
    hidden, _ = dec(dec.embed(torch.tensor([[token]])), torch.tensor([[position]]), key_mask, cache)
    return dec.logits(hidden)[0, -1]


def test_split_stack_round_trip_batches_sessions_of_different_lengths() -> None:
    dec = make(seed=2)
    with torch.no_grad():
        # A batched, right-padded prefill; split() drops each row's padding.
        ids, positions, key_mask = padded_batch(PROMPTS[:2])
        _, batch_cache = dec(dec.embed(ids), positions, key_mask, use_cache=True)
        assert batch_cache is not None
        sessions = batch_cache.split()
        assert [s.length for s in sessions] == [len(p) for p in PROMPTS[:2]]
        assert all(s.key_mask.all() and s.batch_size == 1 for s in sessions)
        next_tokens = [ord("!"), ord("?")]
        alone = [
            step_alone(dec, s, tok, s.length) for s, tok in zip(sessions, next_tokens, strict=True)
        ]

        stacked = KVCache.stack(sessions)
        assert stacked.length == max(len(p) for p in PROMPTS[:2]) and stacked.batch_size == 2
        key_mask = torch.cat([stacked.key_mask, torch.ones(2, 1, dtype=torch.bool)], dim=1)
        positions = torch.tensor([[s.length] for s in sessions])
        hidden, stepped = dec(
            dec.embed(torch.tensor([[t] for t in next_tokens])), positions, key_mask, stacked
        )
        together = dec.logits(hidden)[:, -1]
        for i in range(2):
            torch.testing.assert_close(together[i], alone[i], atol=1e-5, rtol=0)
        # After the step, split again: each session grew by exactly one real position.
        assert stepped is not None
        assert [s.length for s in stepped.split()] == [len(p) + 1 for p in PROMPTS[:2]]


def test_stack_refuses_incompatible_caches() -> None:
    a, b = make(), make(n_kv_head=2)
    with torch.no_grad():
        one = torch.ones(1, 2, dtype=torch.bool)
        _, ca = a(a.embed(torch.tensor([[1, 2]])), torch.arange(2)[None], one, use_cache=True)
        _, cb = b(b.embed(torch.tensor([[1, 2]])), torch.arange(2)[None], one, use_cache=True)
    with pytest.raises(ValueError, match="share"):
        KVCache.stack([ca, cb])
    with pytest.raises(ValueError, match="at least one"):
        KVCache.stack([])
    with pytest.raises(ValueError, match="bool"):
        KVCache(k=ca.k, v=ca.v, key_mask=ca.key_mask.long())


def test_causality_later_tokens_do_not_change_earlier_outputs() -> None:
    dec = make(seed=3)
    a, b = list(b"the blue mug"), list(b"the blue car")
    with torch.no_grad():
        ha, hb = run_alone(dec, a), run_alone(dec, b)
    same = 9  # "the blue " is shared
    torch.testing.assert_close(ha[:same], hb[:same], atol=1e-6, rtol=0)
    assert (ha[same:] - hb[same:]).abs().max() > 1e-3  # twin: the differing tokens do differ


def test_rope_is_relative_shifting_all_positions_changes_nothing() -> None:
    dec = make(seed=4)
    ids = torch.tensor([list(b"shift me")])
    ones = torch.ones(1, 8, dtype=torch.bool)
    with torch.no_grad():
        h0, _ = dec(dec.embed(ids), torch.arange(8)[None], ones)
        h5, _ = dec(dec.embed(ids), torch.arange(5, 13)[None], ones)
        hrev, _ = dec(dec.embed(ids), torch.arange(8).flip(0)[None], ones)
    torch.testing.assert_close(h0, h5, atol=1e-4, rtol=0)
    assert (h0 - hrev).abs().max() > 1e-3  # twin: positions do matter


def test_grouped_query_attention_equals_mha_with_repeated_kv_heads() -> None:
    gqa = make(seed=5, n_kv_head=2)
    mha = make(seed=6)
    hs, group = C // 4, 2
    state = gqa.state_dict()
    for i in range(2):
        for name in ("k", "v"):
            w = state[f"blocks.{i}.attn.{name}.weight"].view(2, hs, C)  # (nkv, hs, C)
            state[f"blocks.{i}.attn.{name}.weight"] = w.repeat_interleave(group, 0).reshape(
                4 * hs, C
            )
    mha.load_state_dict(state)
    seq = list(b"grouped")
    with torch.no_grad():
        torch.testing.assert_close(run_alone(gqa, seq), run_alone(mha, seq), atol=1e-5, rtol=0)
        _, cache = gqa(
            gqa.embed(torch.tensor([seq])),
            torch.arange(7)[None],
            torch.ones(1, 7, dtype=torch.bool),
            use_cache=True,
        )
    assert cache is not None and cache.k[0].shape == (1, 2, 7, hs)


@pytest.fixture
def one_thread():
    # 32-wide matmuls gain nothing from threads, and on a shared CPU they lose a lot.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_tiny_decoder_overfits_a_byte_string(one_thread: None) -> None:
    torch.manual_seed(0)
    dec = Decoder(V, n_layer=2, n_head=4, n_embd=C, max_seq_len=MAX)
    text = torch.tensor([list(b"LLMI3D grounds 3D boxes from one image.")])  # (1, 39)
    x_ids, y_ids = text[:, :-1], text[:, 1:]
    T = x_ids.shape[1]
    positions, key_mask = torch.arange(T)[None], torch.ones(1, T, dtype=torch.bool)
    opt = torch.optim.AdamW(dec.parameters(), lr=1e-2)
    losses = []
    for _ in range(100):
        hidden, _ = dec(dec.embed(x_ids), positions, key_mask)
        loss = torch.nn.functional.cross_entropy(dec.logits(hidden).flatten(0, 1), y_ids.flatten())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] > 5.0  # ~ln(263) at init
    assert losses[-1] < 0.1, losses[-1]  # memorised: ~0.04 after 100 steps


def test_bad_inputs_raise_value_error() -> None:
    dec = make()
    x = dec.embed(torch.tensor([[1, 2, 3]]))
    pos, mask = torch.arange(3)[None], torch.ones(1, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="x must be"):
        dec(x[0], pos, mask)
    with pytest.raises(ValueError, match="x must be"):
        dec(torch.zeros(1, 3, C + 1), pos, mask)
    with pytest.raises(ValueError, match="max_seq_len"):
        dec(x, torch.tensor([[MAX - 1, MAX, MAX + 1]]), mask)
    with pytest.raises(ValueError, match="max_seq_len"):
        dec(x, torch.tensor([[-1, 0, 1]]), mask)
    with pytest.raises(ValueError, match="positions"):
        dec(x, pos.float(), mask)
    with pytest.raises(ValueError, match="key_mask"):
        dec(x, pos, mask.long())
    with pytest.raises(ValueError, match="token ids"):
        dec.embed(torch.tensor([[0, V]]))
    with pytest.raises(ValueError, match="ids must be"):
        dec.embed(torch.tensor([0.5]))
    with pytest.raises(ValueError, match="hidden"):
        dec.logits(torch.zeros(1, 3, C - 1))
    _, cache = dec(x, pos, mask, use_cache=True)
    with pytest.raises(ValueError, match="cache"):
        two = torch.ones(2, 4, dtype=torch.bool)
        dec(dec.embed(torch.tensor([[4], [4]])), torch.tensor([[3], [3]]), two, cache)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"n_embd": 30}, "divisible by n_head"),
        ({"n_embd": 12, "n_head": 4}, "even for RoPE"),
        ({"n_kv_head": 3}, "n_kv_head"),
        ({"mlp": "relu"}, "mlp"),
        ({"n_layer": 0}, "n_layer"),
        ({"lora_rank": -1}, "lora_rank"),
        ({"lora_rank": 4, "lora_targets": ("q", "nope")}, "unknown LoRA targets"),
        ({"lora_rank": 4, "mlp": "gelu", "lora_targets": ("up",)}, "unknown LoRA targets"),
    ],
)
def test_bad_config_raises_value_error(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make(**kw)
