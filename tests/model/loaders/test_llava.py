"""Parity of model/loaders against transformers on tiny random LLaVA-1.5 / ConvNeXt folders."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from model.loaders.build import base_parts, build_model, config_for_folder, resolved_config
from model.loaders.convnext import convnext_key_map, detect_naming, load_convnext
from model.loaders.weights import LoaderError, WeightSource
from model.network.clip_vit import CLIP_MEAN, CLIP_STD, IMAGENET_MEAN, IMAGENET_STD
from model.network.config import LLMI3DConfig
from model.network.encoder import ConvNeXt
from model.network.llmi3d import Batch
from tests.hf_folders import (
    IMAGE_TOKEN,
    needs_transformers,
    tiny_convnext_folder,
    tiny_llava_folder,
)

pytestmark = needs_transformers
ATOL = 1e-4


@pytest.fixture(scope="module")
def llava_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_llava_folder(tmp_path_factory.mktemp("llava"))


@pytest.fixture(scope="module")
def convnext_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_convnext_folder(tmp_path_factory.mktemp("convnext"))


@pytest.fixture(scope="module")
def hf_llava(llava_dir: Path):  # type: ignore[no-untyped-def]
    from transformers import LlavaForConditionalGeneration

    return LlavaForConditionalGeneration.from_pretrained(llava_dir).eval()


def _images(n: int, side: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The same raw images normalised for our encoder (ImageNet) and for CLIP."""
    raw = torch.rand(n, 3, side, side, generator=torch.Generator().manual_seed(seed))

    def norm(mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
        return (raw - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)

    return norm(IMAGENET_MEAN, IMAGENET_STD), norm(CLIP_MEAN, CLIP_STD)


def _tiny(llava_dir: Path, **changes: object) -> LLMI3DConfig:
    return LLMI3DConfig.from_name("tiny", base=str(llava_dir), **changes)


def test_resolved_config_takes_the_folders_numbers(llava_dir: Path) -> None:
    config = resolved_config(_tiny(llava_dir))
    assert (config.lr_size, config.vit_patch, config.vit_dim, config.vit_depth) == (32, 8, 32, 3)
    assert (config.n_layer, config.n_head, config.n_embd) == (2, 4, 64)
    assert config.vocab_size >= 21 and config.n_img_tokens == 16


def test_clip_tower_matches_transformers_feature_layer(llava_dir: Path, ours_and_hf) -> None:  # type: ignore[no-untyped-def]
    model, hf = ours_and_hf
    ours_in, clip_in = _images(2, 32)
    tower = model.encoder.vit
    assert len(tower.blocks) == 2  # feature layer -2 of 3: the last block never runs
    with torch.no_grad():
        expected = hf.model.vision_tower(clip_in, output_hidden_states=True).hidden_states[-2]
        got = tower(ours_in)
    assert got.shape == (2, 16, 32)
    torch.testing.assert_close(got, expected[:, 1:], atol=ATOL, rtol=0)
    # The class token really is dropped, and the last layer really is skipped.
    assert not torch.allclose(got, expected[:, :-1], atol=ATOL)


@pytest.fixture(scope="module")
def ours_and_hf(llava_dir: Path, hf_llava):  # type: ignore[no-untyped-def]
    model = build_model(_tiny(llava_dir, use_hr_branch=False)).eval()
    return model, hf_llava


def test_projector_matches_llava_image_features(ours_and_hf) -> None:  # type: ignore[no-untyped-def]
    model, hf = ours_and_hf
    ours_in, clip_in = _images(2, 32, seed=1)
    with torch.no_grad():
        feats = hf.model.vision_tower(clip_in, output_hidden_states=True).hidden_states[-2][:, 1:]
        expected = hf.model.multi_modal_projector(feats)
        tokens, _, _ = model.encoder.forward_features(torch.zeros(2, 3, 64, 64), ours_in)
        got = model.projector(tokens)
    torch.testing.assert_close(got, expected, atol=ATOL, rtol=0)


def test_llm_logits_match_llama(ours_and_hf) -> None:  # type: ignore[no-untyped-def]
    model, hf = ours_and_hf
    ids = torch.tensor([[1, 5, 9, 4, 12, 7, 2], [1, 8, 8, 6, 4, 3, 11]])
    T = ids.shape[1]
    with torch.no_grad():
        lm = hf.model.language_model(input_ids=ids).last_hidden_state
        expected = hf.lm_head(lm)
        hidden, _ = model.decoder(model.decoder.embed(ids), torch.arange(T).expand(2, T), ids > -1)
        got = model.decoder.logits(hidden)[..., : expected.shape[-1]]
    torch.testing.assert_close(got, expected, atol=ATOL, rtol=0)


def test_whole_llava_forward_matches_without_hr_branch(ours_and_hf) -> None:  # type: ignore[no-untyped-def]
    """use_hr_branch=False: LLMI3D's image path is LLaVA's, so the logits of <bos> <image>×16
    text equal LlavaForConditionalGeneration's on the same image."""
    model, hf = ours_and_hf
    ours_in, clip_in = _images(1, 32, seed=2)
    text = [5, 9, 4, 12]
    ids = torch.tensor([[1, *[IMAGE_TOKEN] * 16, *text]])
    T = ids.shape[1]
    with torch.no_grad():
        expected = hf(input_ids=ids, pixel_values=clip_in).logits
        batch = Batch(
            hr=torch.zeros(1, 3, 64, 64),
            lr=ours_in,
            ids=ids,
            key_mask=torch.ones(1, T, dtype=torch.bool),
            positions=torch.arange(T)[None],
            lengths=torch.tensor([T]),
            query_index=torch.tensor([-1]),
            K=torch.eye(3, dtype=torch.float64)[None],
        )
        got = model(batch, with_logits=True)["logits"][..., : expected.shape[-1]]
    torch.testing.assert_close(got, expected, atol=ATOL, rtol=0)


def test_convnext_hf_layout_matches_transformers(convnext_dir: Path) -> None:
    from transformers import ConvNextModel

    hf = ConvNextModel.from_pretrained(convnext_dir).eval()
    source = WeightSource(convnext_dir)
    assert detect_naming(source.keys()) == "hf"
    ours = load_convnext(ConvNeXt((16, 32), (1, 2)), source).eval()
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        last = hf(x).last_hidden_state  # (B, C, h, w), before HF's pooled LayerNorm
        # Ours applies that LayerNorm at every cell (the module docstring says why).
        expected = F.layer_norm(
            last.permute(0, 2, 3, 1), (32,), hf.layernorm.weight, hf.layernorm.bias, 1e-6
        )
        got = ours(x)
        trunk = ours.stages[1](ours.downsample[0](ours.stages[0](ours.stem(x))))
    torch.testing.assert_close(trunk, last, atol=ATOL, rtol=0)
    torch.testing.assert_close(got, expected.permute(0, 3, 1, 2), atol=ATOL, rtol=0)


# timm / OpenCLIP names of the HF keys above, written out from timm's ConvNeXt module layout.
TIMM_NAMES = {
    "embeddings.patch_embeddings": "stem.0",
    "embeddings.layernorm": "stem.1",
    "encoder.stages.1.downsampling_layer.0": "stages.1.downsample.0",
    "encoder.stages.1.downsampling_layer.1": "stages.1.downsample.1",
    "layernorm": "head.norm",
}
TIMM_BLOCK = {"dwconv": "conv_dw", "layernorm": "norm", "pwconv1": "mlp.fc1", "pwconv2": "mlp.fc2"}


def _timm_name(hf_key: str) -> str:
    module, _, param = hf_key.rpartition(".")
    if module in TIMM_NAMES:
        return f"{TIMM_NAMES[module]}.{param}"
    parts = hf_key.split(".")  # encoder.stages.i.layers.j.<module>[.param]
    stage, block, rest = parts[2], parts[4], parts[5:]
    if rest == ["layer_scale_parameter"]:
        return f"stages.{stage}.blocks.{block}.gamma"
    return f"stages.{stage}.blocks.{block}.{TIMM_BLOCK[rest[0]]}.{rest[1]}"


@pytest.mark.parametrize("prefix", ["", "visual.trunk."])
def test_convnext_timm_and_openclip_naming_load_the_same_weights(
    convnext_dir: Path, tmp_path: Path, prefix: str
) -> None:
    source = WeightSource(convnext_dir)
    state = dict(source.read(source.keys()))
    renamed = {prefix + _timm_name(k): v for k, v in state.items()}
    renamed[prefix + "head.fc.weight"] = torch.zeros(10, 32)  # a classifier: skipped
    if prefix:  # an OpenCLIP file holds the text tower too
        renamed["transformer.resblocks.0.attn.in_proj_weight"] = torch.zeros(3, 3)
        renamed["visual.head.proj.weight"] = torch.zeros(4, 32)
    path = tmp_path / "convnext_timm.safetensors"
    save_file(renamed, str(path))
    timm_source = WeightSource(path)
    assert detect_naming(timm_source.keys()) == "timm"
    a = load_convnext(ConvNeXt((16, 32), (1, 2)), source)
    b = load_convnext(ConvNeXt((16, 32), (1, 2)), timm_source)
    for (name, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        torch.testing.assert_close(pa, pb, msg=name)


def test_unknown_convnext_weight_is_refused(convnext_dir: Path, tmp_path: Path) -> None:
    source = WeightSource(convnext_dir)
    state = dict(source.read(source.keys())) | {
        "encoder.stages.0.layers.0.grn.weight": torch.ones(16)
    }
    path = tmp_path / "v2.safetensors"
    save_file(state, str(path))
    with pytest.raises(LoaderError, match="grn"):
        convnext_key_map(WeightSource(path).keys())
    with pytest.raises(LoaderError, match="not a ConvNeXt"):
        detect_naming(["blocks.0.weight"])


def test_llmi3d_7b_builds_from_folders_with_both_branches(
    llava_dir: Path, convnext_dir: Path
) -> None:
    config = config_for_folder(llava_dir, hr_base=str(convnext_dir), hr_size=64)
    assert config.name == "llmi3d-7b" and config.lora_rank == 64
    model = build_model(config).eval()
    c = model.config
    assert (c.convnext_dims, c.convnext_depths, c.vit_dim, c.n_embd) == ((16, 32), (1, 2), 32, 64)
    # The paper's recipe: LoRA, fusion, projector, heads, query train; CLIP, ConvNeXt, LLM frozen.
    trainable = {model.parameter_part(n) for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == {"lora", "encoder_fusion", "projector", "heads", "query"}
    assert base_parts(c) == ("encoder.vit.", "decoder.", "encoder.convnext.")
    hf_conv = WeightSource(convnext_dir).get("encoder.stages.1.layers.1.pwconv2.weight")
    torch.testing.assert_close(model.encoder.convnext.stages[1][1].fc2.weight, hf_conv)
    tok = model.tokenizer
    assert tok.encode("the red car") == [4, 6, 8]
    assert {tok.pos_id, tok.query_id} <= set(range(c.vocab_size))


def _edited_folder(src: Path, dst: Path, edit: dict) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).symlink_to(f)
    (dst / "config.json").unlink()
    config = json.loads((src / "config.json").read_text())
    for key, value in edit.items():
        if isinstance(value, dict):
            config[key] = {**config.get(key, {}), **value}
        else:
            config[key] = value
    (dst / "config.json").write_text(json.dumps(config))
    return dst


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ({"model_type": "llava_next"}, "is not 'llava'"),
        ({"vision_config": {"model_type": "siglip_vision_model"}}, "siglip"),
        ({"vision_feature_select_strategy": "full"}, "'full'"),
        ({"vision_feature_layer": [-2, -5]}, "one int layer"),
        ({"projector_hidden_act": "relu"}, "relu"),
        ({"text_config": {"rope_scaling": {"type": "linear", "factor": 2.0}}}, "rope_scaling"),
    ],
)
def test_folders_it_cannot_represent_are_refused(
    llava_dir: Path, tmp_path: Path, edit: dict, match: str
) -> None:
    folder = _edited_folder(llava_dir, tmp_path / "edited", edit)
    with pytest.raises(LoaderError, match=match):
        build_model(_tiny(folder))


def test_missing_folder_tokenizer_and_foreign_weights_are_refused(
    llava_dir: Path, tmp_path: Path
) -> None:
    with pytest.raises(LoaderError, match="does not exist"):
        build_model(_tiny(tmp_path / "nowhere"))
    with pytest.raises(LoaderError, match="not a LLaVA"):
        config_for_folder(tmp_path)
    no_tok = tmp_path / "no_tokenizer"
    no_tok.mkdir()
    for f in llava_dir.iterdir():
        if not f.name.startswith("tokenizer"):
            (no_tok / f.name).symlink_to(f)
    with pytest.raises(LoaderError, match="no tokenizer"):
        build_model(_tiny(no_tok))
    extra = _edited_folder(llava_dir, tmp_path / "extra", {})
    save_file({"image_newline": torch.zeros(4)}, str(extra / "extra.safetensors"))
    (extra / "model.safetensors.index.json").unlink()
    with pytest.raises(LoaderError, match="image_newline"):
        build_model(_tiny(extra))


def test_tokenizer_padded_to_the_embedding_rows(llava_dir: Path) -> None:
    """llava-1.5-hf pads its embedding past the tokenizer (32064 rows, 32002 tokens)."""
    from model.loaders.hf_tokenizer import HFTokenizerAdapter
    from model.loaders.tokenizers import tokenizer_from_dict

    tok = HFTokenizerAdapter(llava_dir, min_vocab_size=64)
    assert tok.vocab_size == 64 and tok.n_tokens < 64
    assert tok.decode([4, 6, 60]) == "the red"  # a padding row decodes to nothing
    with pytest.raises(ValueError, match="token ids"):
        tok.decode([64])
    assert tokenizer_from_dict(tok.to_dict()).vocab_size == 64
