"""LoRA adapters in peft format: our export loads in peft, peft's adapters load in ours."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from model.loaders.llama import load_llama_decoder
from model.loaders.peft_format import (
    ADAPTER_CONFIG,
    ADAPTER_WEIGHTS,
    export_peft,
    import_peft,
    read_adapter_config,
)
from model.network.decoder import Decoder
from model.network.lora import lora_modules
from tests.hf_folders import needs_transformers

pytestmark = needs_transformers
ATOL = 1e-5
TARGETS = ("q", "v", "o", "gate", "down")
PEFT_TARGETS = ["q_proj", "v_proj", "o_proj", "gate_proj", "down_proj"]
IDS = [[1, 7, 3, 9, 12, 4, 0, 5], [2, 2, 8, 15, 6, 1, 3, 11]]


@pytest.fixture(scope="module")
def llama_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    config = LlamaConfig(
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        vocab_size=20,
        max_position_embeddings=64,
    )
    folder = tmp_path_factory.mktemp("llama")
    LlamaForCausalLM(config).save_pretrained(folder)
    return folder


def _ours(folder: Path, rank: int = 4, alpha: float = 8.0) -> Decoder:
    return load_llama_decoder(folder, lora_rank=rank, lora_alpha=alpha, lora_targets=TARGETS)


def _our_logits(dec: Decoder) -> torch.Tensor:
    ids = torch.tensor(IDS)
    B, T = ids.shape
    with torch.no_grad():
        hidden, _ = dec(
            dec.embed(ids), torch.arange(T).expand(B, T), torch.ones(B, T, dtype=torch.bool)
        )
        return dec.logits(hidden)


def _hf(folder: Path):  # type: ignore[no-untyped-def]
    from transformers import LlamaForCausalLM

    return LlamaForCausalLM.from_pretrained(folder).eval()


def test_exported_adapter_loads_in_peft_with_the_same_outputs(
    llama_dir: Path, tmp_path: Path
) -> None:
    from peft import PeftModel

    dec = _ours(llama_dir)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in lora_modules(dec):
            m.lora_B.copy_(torch.randn(m.lora_B.shape, generator=g) * 0.3)
    out = export_peft(dec, tmp_path / "adapter", base=str(llama_dir))
    config = json.loads((out / ADAPTER_CONFIG).read_text())
    assert (config["r"], config["lora_alpha"], sorted(config["target_modules"])) == (
        4,
        8.0,
        sorted(PEFT_TARGETS),
    )
    peft_model = PeftModel.from_pretrained(_hf(llama_dir), out).eval()
    with torch.no_grad():
        expected = peft_model(input_ids=torch.tensor(IDS)).logits
        base = _hf(llama_dir)(input_ids=torch.tensor(IDS)).logits
    got = _our_logits(dec)
    assert (expected - base).abs().max() > 1e-2  # the adapter changes the outputs
    torch.testing.assert_close(got, expected, atol=ATOL, rtol=0)


def test_peft_adapter_imports_with_the_same_outputs(llama_dir: Path, tmp_path: Path) -> None:
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(2)
    config = LoraConfig(r=4, lora_alpha=8, target_modules=PEFT_TARGETS, init_lora_weights=False)
    peft_model = get_peft_model(_hf(llama_dir), config).eval()
    peft_model.save_pretrained(tmp_path / "theirs")
    with torch.no_grad():
        expected = peft_model(input_ids=torch.tensor(IDS)).logits
    dec = _ours(llama_dir)
    assert import_peft(dec, tmp_path / "theirs") == 2 * len(TARGETS)
    torch.testing.assert_close(_our_logits(dec), expected, atol=ATOL, rtol=0)
    # Round trip: our export of the imported factors equals peft's file.
    export_peft(dec, tmp_path / "again", base=None)
    from safetensors.torch import load_file

    a, b = (
        load_file(str(tmp_path / "theirs" / ADAPTER_WEIGHTS)),
        load_file(str(tmp_path / "again" / ADAPTER_WEIGHTS)),
    )
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k])


def test_mismatched_or_unsupported_adapters_are_refused(llama_dir: Path, tmp_path: Path) -> None:
    export_peft(_ours(llama_dir), tmp_path / "a", base=None)
    with pytest.raises(ValueError, match="lora_rank"):
        import_peft(_ours(llama_dir, rank=8), tmp_path / "a")
    wrong_targets = load_llama_decoder(llama_dir, lora_rank=4, lora_alpha=8.0, lora_targets=("q",))
    with pytest.raises(ValueError, match="no LoRA on"):
        import_peft(wrong_targets, tmp_path / "a")
    cfg = json.loads((tmp_path / "a" / ADAPTER_CONFIG).read_text())
    (tmp_path / "a" / ADAPTER_CONFIG).write_text(json.dumps({**cfg, "use_dora": True}))
    with pytest.raises(ValueError, match="use_dora"):
        read_adapter_config(tmp_path / "a")
    with pytest.raises(FileNotFoundError, match="not a peft adapter"):
        read_adapter_config(tmp_path)
