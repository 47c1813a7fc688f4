"""`llmi3d train` on a model built from a LLaVA-1.5 folder: its checkpoint holds only its own
tensors, the LoRA goes to peft format, and peft loads that adapter on the LLaVA base."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from model.loaders.build import adapter_dir, load_model
from model.pipeline.grounder import Grounder
from model.training.settings import TrainSettings
from model.training.train import Trainer
from tests.hf_folders import needs_transformers, tiny_convnext_folder, tiny_llava_folder

pytestmark = needs_transformers


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Trainer]:
    root = tmp_path_factory.mktemp("base")
    llava = tiny_llava_folder(root / "llava")
    convnext = tiny_convnext_folder(root / "convnext")
    settings = TrainSettings(
        config="tiny",
        overrides={
            "base": str(llava),
            "hr_base": str(convnext),
            "lora_rank": 4,
            # The paper's recipe (llmi3d-7b's): the pretrained backbones and LLM stay frozen.
            "trainable": ["lora", "encoder_fusion", "projector", "heads", "query"],
        },
        data="synthetic:0:8",
        prompt_kinds=("caption", "vqa"),
        steps=2,
        batch_size=2,
        lr=1e-2,
        warmup_steps=1,
        out=str(root / "run"),
        progress=False,
        plot=False,
        threads=1,
    )
    trainer = Trainer(settings)
    trainer.train()
    return llava, root / "run" / "checkpoint.safetensors", trainer


def test_checkpoint_keeps_only_what_the_folders_do_not_hold(trained) -> None:  # type: ignore[no-untyped-def]
    _, ckpt, trainer = trained
    keys = load_file(str(ckpt)).keys()
    assert not any(k.startswith(("decoder.", "encoder.vit.", "encoder.convnext.")) for k in keys)
    assert {"query_embedding", "projector.0.weight"} <= set(keys)
    assert any(k.startswith("encoder.fusion.") for k in keys)
    assert any(k.startswith("heads.") for k in keys)
    card = json.loads(ckpt.with_suffix(".json").read_text())
    assert card["config"]["base"] and card["tokenizer"]["type"] == "hf"
    adapter = adapter_dir(ckpt)
    assert (adapter / "adapter_config.json").is_file()
    assert (adapter / "adapter_model.safetensors").is_file()
    # Reloaded from card + folders + adapter, the model is the trained one, tensor for tensor.
    model, _ = load_model(ckpt)
    ours = trainer.model.state_dict()
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, ours[key], msg=key)
    lora_b = [v for k, v in ours.items() if k.endswith("lora_B")]
    assert any(float(b.abs().max()) > 0 for b in lora_b)  # training moved the adapters


def test_peft_loads_the_adapter_on_the_llava_base(trained) -> None:  # type: ignore[no-untyped-def]
    from peft import PeftModel
    from transformers import LlavaForConditionalGeneration

    llava, ckpt, trainer = trained
    peft_model = PeftModel.from_pretrained(
        LlavaForConditionalGeneration.from_pretrained(llava), adapter_dir(ckpt)
    ).eval()
    ids = torch.tensor([[1, 5, 9, 4, 12, 7, 2]])
    T = ids.shape[1]
    decoder = trainer.model.decoder.eval()
    with torch.no_grad():
        expected = peft_model(input_ids=ids).logits
        hidden, _ = decoder(
            decoder.embed(ids), torch.arange(T)[None], torch.ones(1, T, dtype=torch.bool)
        )
        got = decoder.logits(hidden)[..., : expected.shape[-1]]
        base = LlavaForConditionalGeneration.from_pretrained(llava)(input_ids=ids).logits
    assert (expected - base).abs().max() > 1e-4  # the adapter is applied by peft
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)


def test_grounder_serves_the_checkpoint_in_bfloat16(trained) -> None:  # type: ignore[no-untyped-def]
    _, ckpt, _ = trained
    grounder = Grounder.from_pretrained(ckpt, dtype="bfloat16")
    assert grounder.model.decoder.wte.weight.dtype == torch.bfloat16
    assert grounder.model.encoder.vit.patch_embed.weight.dtype == torch.bfloat16
    assert grounder.model.encoder.convnext.stem[0].weight.dtype == torch.bfloat16
    assert grounder.model.heads.parameters().__next__().dtype == torch.float32
    with pytest.raises(ValueError, match="dtype must be one of"):
        Grounder.from_pretrained(ckpt, dtype="int8")


def test_continuing_a_base_built_checkpoint_with_from_is_refused(trained, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, ckpt, _ = trained
    settings = TrainSettings(
        config="tiny", init_from=str(ckpt), steps=1, out=str(tmp_path), progress=False
    )
    with pytest.raises(ValueError, match="--resume"):
        Trainer(settings)


def test_amp_training_keeps_frozen_folder_weights_in_bfloat16(tmp_path: Path) -> None:
    llava = tiny_llava_folder(tmp_path / "llava")
    settings = TrainSettings(
        config="tiny",
        overrides={"base": str(llava), "trainable": ["lora", "encoder_fusion", "heads", "query"]},
        data="synthetic:0:4",
        steps=2,
        batch_size=2,
        amp=True,
        out=str(tmp_path / "run"),
        progress=False,
        plot=False,
        threads=1,
    )
    trainer = Trainer(settings)
    result = trainer.train()
    model = trainer.model
    assert model.decoder.blocks[0].attn.q.weight.dtype == torch.bfloat16  # frozen: bf16
    assert model.decoder.blocks[0].attn.q.lora_A.dtype == torch.float32  # trains: fp32
    assert model.heads.parameters().__next__().dtype == torch.float32
    assert torch.isfinite(torch.tensor(result.final_loss))
