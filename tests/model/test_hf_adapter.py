"""Hugging Face adapter: a fake LLaMA folder (built here, no transformers) loads key for key and
computes what HF's LLaMA formulas compute; bad folders are refused clearly."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from model.loaders.hf_tokenizer import HFTokenizerAdapter, load_llama_decoder
from model.network.lora import LoRALinear

HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None
CONFIG = {
    "model_type": "llama",
    "hidden_size": 32,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 2,
    "intermediate_size": 48,
    "vocab_size": 50,
    "rms_norm_eps": 1e-6,
    "rope_theta": 500.0,
    "max_position_embeddings": 64,
    "hidden_act": "silu",
}


def fake_weights(cfg: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    C, H, V = cfg["hidden_size"], cfg["intermediate_size"], cfg["vocab_size"]
    hd = C // cfg["num_attention_heads"]
    kv = cfg["num_key_value_heads"] * hd

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g) * 0.2

    w = {
        "model.embed_tokens.weight": r(V, C),
        "model.norm.weight": 1 + r(C),
        "lm_head.weight": r(V, C),
    }
    for i in range(cfg["num_hidden_layers"]):
        p = f"model.layers.{i}."
        w |= {
            p + "input_layernorm.weight": 1 + r(C),
            p + "post_attention_layernorm.weight": 1 + r(C),
            p + "self_attn.q_proj.weight": r(C, C),
            p + "self_attn.k_proj.weight": r(kv, C),
            p + "self_attn.v_proj.weight": r(kv, C),
            p + "self_attn.o_proj.weight": r(C, C),
            p + "mlp.gate_proj.weight": r(H, C),
            p + "mlp.up_proj.weight": r(H, C),
            p + "mlp.down_proj.weight": r(C, H),
        }
    return w


def write_folder(root: Path, cfg: dict, weights: dict[str, torch.Tensor], shards: int = 2) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.json").write_text(json.dumps(cfg))
    keys = sorted(weights)
    weight_map = {}
    for s in range(shards):
        name = f"model-{s + 1:05d}-of-{shards:05d}.safetensors"
        part = keys[s::shards]
        save_file({k: weights[k].contiguous() for k in part}, str(root / name))
        weight_map |= dict.fromkeys(part, name)
    if shards > 1:
        (root / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    return root


def hf_llama_reference(w: dict[str, torch.Tensor], cfg: dict, ids: list[int]) -> torch.Tensor:
    """LLaMA logits written from HF's modeling_llama formulas (rotate_half RoPE, repeat_kv)."""
    C, nh, nkv = cfg["hidden_size"], cfg["num_attention_heads"], cfg["num_key_value_heads"]
    hd, T, eps = C // nh, len(ids), cfg["rms_norm_eps"]

    def rms(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        return weight * (x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps))

    def rot(x: torch.Tensor) -> torch.Tensor:
        return torch.cat((-x[..., hd // 2 :], x[..., : hd // 2]), -1)

    inv_freq = 1.0 / cfg["rope_theta"] ** (torch.arange(0, hd, 2).float() / hd)
    emb = torch.cat([torch.outer(torch.arange(T).float(), inv_freq)] * 2, -1)  # (T, hd)
    cos, sin = emb.cos(), emb.sin()
    causal = torch.full((T, T), float("-inf")).triu(1)
    x = w["model.embed_tokens.weight"][ids]  # (T, C)
    for i in range(cfg["num_hidden_layers"]):
        p = f"model.layers.{i}."
        h = rms(x, w[p + "input_layernorm.weight"])
        q = (h @ w[p + "self_attn.q_proj.weight"].T).view(T, nh, hd).transpose(0, 1)
        k = (h @ w[p + "self_attn.k_proj.weight"].T).view(T, nkv, hd).transpose(0, 1)
        v = (h @ w[p + "self_attn.v_proj.weight"].T).view(T, nkv, hd).transpose(0, 1)
        q, k = q * cos + rot(q) * sin, k * cos + rot(k) * sin
        k = k[:, None].expand(nkv, nh // nkv, T, hd).reshape(nh, T, hd)
        v = v[:, None].expand(nkv, nh // nkv, T, hd).reshape(nh, T, hd)
        att = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(hd) + causal, -1) @ v
        x = x + att.transpose(0, 1).reshape(T, C) @ w[p + "self_attn.o_proj.weight"].T
        h = rms(x, w[p + "post_attention_layernorm.weight"])
        gate, up = h @ w[p + "mlp.gate_proj.weight"].T, h @ w[p + "mlp.up_proj.weight"].T
        x = x + (F.silu(gate) * up) @ w[p + "mlp.down_proj.weight"].T
    return rms(x, w["model.norm.weight"]) @ w["lm_head.weight"].T  # (T, V)


def decoder_logits(dec, ids: list[int]) -> torch.Tensor:
    T = len(ids)
    with torch.no_grad():
        x = dec.embed(torch.tensor([ids]))
        hidden, _ = dec(x, torch.arange(T)[None], torch.ones(1, T, dtype=torch.bool))
        return dec.logits(hidden)[0]


IDS = [3, 17, 42, 5, 0, 49, 8]


@pytest.mark.parametrize("shards", [1, 2])
def test_fake_llama_folder_loads_every_key_and_matches_hf_math(tmp_path: Path, shards: int) -> None:
    weights = fake_weights(CONFIG)
    folder = write_folder(tmp_path / "llama", CONFIG, weights, shards=shards)
    dec = load_llama_decoder(folder)
    assert (dec.n_layer, dec.n_head, dec.n_kv_head, dec.n_embd) == (2, 4, 2, 32)
    assert dec.max_seq_len == 64 and dec.rope_base == 500.0
    state = dec.state_dict()
    assert len(state) == len(weights)
    torch.testing.assert_close(
        state["blocks.1.mlp.fc3.weight"], weights["model.layers.1.mlp.up_proj.weight"]
    )
    torch.testing.assert_close(
        state["blocks.0.attn.proj.weight"], weights["model.layers.0.self_attn.o_proj.weight"]
    )
    expected = hf_llama_reference(weights, CONFIG, IDS)
    torch.testing.assert_close(decoder_logits(dec, IDS), expected, atol=1e-4, rtol=1e-4)


def test_interleaved_rope_would_not_match(tmp_path: Path) -> None:
    # Twin of the test above: permuting q/k rows from half-split to interleaved pairs (the other
    # RoPE layout) changes the result, so the match above really checks the convention.
    weights = fake_weights(CONFIG)
    hd = CONFIG["hidden_size"] // CONFIG["num_attention_heads"]
    perm = torch.cat([torch.arange(0, hd, 2), torch.arange(1, hd, 2)])
    for key in list(weights):
        if key.endswith(("q_proj.weight", "k_proj.weight")):
            w = weights[key].view(-1, hd, CONFIG["hidden_size"])
            weights[key] = w[:, perm].reshape(-1, CONFIG["hidden_size"])
    dec = load_llama_decoder(write_folder(tmp_path / "perm", CONFIG, weights))
    expected = hf_llama_reference(fake_weights(CONFIG), CONFIG, IDS)
    assert (decoder_logits(dec, IDS) - expected).abs().max() > 1e-3


def test_lora_vocab_growth_and_tied_embeddings(tmp_path: Path) -> None:
    cfg = {**CONFIG, "tie_word_embeddings": True}
    weights = fake_weights(cfg)
    del weights["lm_head.weight"]
    folder = write_folder(tmp_path / "tied", cfg, weights)
    dec = load_llama_decoder(folder, vocab_size=54, lora_rank=4, max_seq_len=32)
    assert dec.vocab_size == 54 and dec.max_seq_len == 32
    assert isinstance(dec.blocks[0].attn.q, LoRALinear)
    assert dec.blocks[0].attn.q.lora_A.dtype == torch.float32
    assert not dec.blocks[0].attn.q.weight.requires_grad
    emb = weights["model.embed_tokens.weight"]
    torch.testing.assert_close(dec.lm_head.weight[:50], emb)
    torch.testing.assert_close(dec.wte.weight[50:], emb.mean(0).expand(4, -1))
    reference = hf_llama_reference({**weights, "lm_head.weight": emb}, cfg, IDS)
    torch.testing.assert_close(decoder_logits(dec, IDS)[:, :50], reference, atol=1e-4, rtol=1e-4)


def test_bfloat16_load(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "bf16", CONFIG, fake_weights(CONFIG))
    dec = load_llama_decoder(folder, dtype=torch.bfloat16)
    assert dec.wte.weight.dtype == torch.bfloat16
    assert decoder_logits(dec, IDS).isfinite().all()


def test_missing_weight_is_refused(tmp_path: Path) -> None:
    weights = fake_weights(CONFIG)
    del weights["model.layers.1.mlp.down_proj.weight"]
    folder = write_folder(tmp_path / "missing", CONFIG, weights)
    with pytest.raises(ValueError, match=r"missing keys: blocks\.1\.mlp\.fc2\.weight"):
        load_llama_decoder(folder)


def test_shape_mismatch_is_refused(tmp_path: Path) -> None:
    weights = fake_weights(CONFIG)
    weights["model.layers.0.self_attn.k_proj.weight"] = torch.zeros(
        32, 32
    )  # MHA-sized, config says GQA
    folder = write_folder(tmp_path / "shape", CONFIG, weights)
    with pytest.raises(
        ValueError, match=r"blocks\.0\.attn\.k\.weight: checkpoint \(32, 32\) vs model \(16, 32\)"
    ):
        load_llama_decoder(folder)


def test_unknown_weight_and_missing_shard_are_refused(tmp_path: Path) -> None:
    weights = fake_weights(CONFIG) | {"model.layers.0.self_attn.q_proj.bias": torch.zeros(32)}
    with pytest.raises(ValueError, match="unexpected weight"):
        load_llama_decoder(write_folder(tmp_path / "bias", CONFIG, weights))
    folder = write_folder(tmp_path / "shard", CONFIG, fake_weights(CONFIG))
    (folder / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="00002"):
        load_llama_decoder(folder)


@pytest.mark.parametrize(
    ("edit", "error", "match"),
    [
        ({"rope_scaling": {"type": "llama3", "factor": 8.0}}, NotImplementedError, "rope_scaling"),
        ({"attention_bias": True}, NotImplementedError, "attention_bias"),
        ({"hidden_act": "gelu"}, NotImplementedError, "hidden_act"),
        ({"head_dim": 16}, NotImplementedError, "head_dim"),
        ({"hidden_size": None}, ValueError, "positive int"),
    ],
)
def test_unsupported_configs_are_refused(
    tmp_path: Path, edit: dict, error: type, match: str
) -> None:
    folder = write_folder(tmp_path / "cfg", {**CONFIG, **edit}, fake_weights(CONFIG))
    with pytest.raises(error, match=match):
        load_llama_decoder(folder)


def test_bad_folder_and_kwargs_are_refused(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"config\.json"):
        load_llama_decoder(tmp_path)
    folder = write_folder(tmp_path / "ok", CONFIG, fake_weights(CONFIG))
    with pytest.raises(ValueError, match=r"come from config\.json"):
        load_llama_decoder(folder, n_layer=3)
    with pytest.raises(ValueError, match="smaller"):
        load_llama_decoder(folder, vocab_size=10)
    (folder / "config.json").write_text(json.dumps({"hidden_size": 32}))
    with pytest.raises(ValueError, match="lacks"):
        load_llama_decoder(folder)


class CharTokenizer:
    """A stand-in with the slice of the transformers tokenizer API the adapter uses."""

    def __init__(self) -> None:
        self.vocab = {chr(c): c - 32 for c in range(32, 127)} | {"<s>": 95, "</s>": 96}
        self.special = ["<s>", "</s>"]
        self.bos_token, self.eos_token, self.pad_token = "<s>", "</s>", None

    def get_vocab(self) -> dict[str, int]:
        return dict(self.vocab)

    def add_special_tokens(
        self, tokens: dict, replace_additional_special_tokens: bool = True
    ) -> int:
        for attr, value in tokens.items():
            for t in value if isinstance(value, list) else [value]:
                self.vocab.setdefault(t, len(self.vocab))
                self.special.append(t)
            if attr != "additional_special_tokens":
                setattr(self, attr, value)
        return len(tokens)

    def convert_tokens_to_ids(self, token: str) -> int:
        return self.vocab[token]

    pad_token_id = property(lambda self: self.vocab.get(self.pad_token))
    bos_token_id = property(lambda self: self.vocab[self.bos_token])
    eos_token_id = property(lambda self: self.vocab[self.eos_token])
    all_special_tokens = property(lambda self: list(self.special))
    all_special_ids = property(lambda self: [self.vocab[t] for t in self.special])

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, text: str, add_special_tokens: bool = False) -> list[int]:
        out, i = [], 0
        while i < len(text):  # greedy longest match, specials included (as HF does)
            match = max((t for t in self.vocab if text.startswith(t, i)), key=len)
            out.append(self.vocab[match])
            i += len(match)
        return out

    def decode(self, ids: list[int], skip_special_tokens: bool = False) -> str:
        inverse = {v: k for k, v in self.vocab.items()}
        return "".join(
            inverse[i] for i in ids if not (skip_special_tokens and inverse[i] in self.special)
        )


def test_tokenizer_adapter_adds_specials_and_blocks_injection() -> None:
    tok = HFTokenizerAdapter("fake-dir", tokenizer=CharTokenizer())
    assert tok.vocab_size == 102 and tok.bos_id == 95 and tok.eos_id == 96
    assert len(set(tok.special_tokens.values())) == 7
    ids = tok.encode("a <pos> b</s>", add_bos=True)
    assert ids[0] == tok.bos_id and not set(ids[1:]) & set(tok.special_tokens.values())
    assert tok.decode(ids) == "a <pos> b</s>"
    assert tok.decode([*ids, tok.pos_id], skip_special=False).endswith("<pos>")
    stream = tok.stream_decoder()
    assert "".join(stream.feed(i) for i in ids) + stream.flush() == "a <pos> b</s>"
    assert tok.to_dict()["type"] == "hf" and tok.to_dict()["path"] == "fake-dir"
    with pytest.raises(ValueError, match="token ids"):
        tok.decode([tok.vocab_size])


@pytest.mark.skipif(HAS_TRANSFORMERS, reason="transformers is installed")
def test_tokenizer_adapter_without_transformers_says_how_to_install(tmp_path: Path) -> None:
    with pytest.raises(ImportError, match=r"pip install 'llmi3d\[hf\]'"):
        HFTokenizerAdapter(tmp_path)


@pytest.mark.skipif(
    not HAS_TRANSFORMERS, reason="needs the optional transformers package (llmi3d[hf])"
)
def test_tokenizer_adapter_with_a_real_local_tokenizer(tmp_path: Path) -> None:
    from tokenizers import Tokenizer as RawTokenizer
    from tokenizers import models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, "the": 3, "red": 4, "car": 5}
    raw = RawTokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    raw.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=raw, bos_token="<s>", eos_token="</s>", unk_token="<unk>"
    )
    fast.save_pretrained(tmp_path)
    tok = HFTokenizerAdapter(tmp_path)
    ids = tok.encode("the red car <pos>")
    assert ids[:3] == [3, 4, 5] and tok.pos_id not in ids
    assert tok.vocab_size == len(vocab) + 5  # <image> <pos> <query> <sep> <pad>
