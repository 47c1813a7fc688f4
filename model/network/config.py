"""Model configuration for LLMI3D (DESIGN sections 2 and 7).

`LLMI3DConfig` holds every number that shapes the network: the HR ConvNeXt and LR ViT of the
image encoder (section 2.1), the LLM and its LoRA adapters (section 2.5), the virtual camera of
the geometry decoding (section 2.3), the ablation switches of the paper's baselines (section 2.6)
and the loss weights. It checks itself in `__post_init__` (ValueError naming the bad value) and
round-trips through `to_dict` / `from_dict` / JSON files, so a checkpoint's model card rebuilds
the exact network.

Named variants live in `CONFIGS` (timm-style registry, `register_config`):

- `tiny`: random init, for tests; a forward pass takes milliseconds.
- `small`: the size the shipped model is trained at (~5-9 M parameters).
- `default`: small's numbers; its weights are the shipped checkpoint `model/checkpoints/default`.
- `llmi3d-7b`: paper scale (ConvNeXt-L, CLIP ViT-L/14 at 336 px, LLaMA-2-7B, LoRA r=64 α=16);
  validated here, never instantiated in tests.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEPTH_MODES = ("virtual+height", "virtual", "height", "metric", "direct_xyz")
ROTATION_MODES = ("6d_allocentric", "6d_egocentric", "euler")
BOX_DECODINGS = ("query", "text")
MLP_KINDS = ("swiglu", "gelu")
# Parameter groups that `LLMI3D.set_trainable` understands (model/network/llmi3d.py).
TRAINABLE_PARTS = (
    "encoder_backbone",  # HR ConvNeXt + LR ViT
    "encoder_fusion",  # Conv_spatial, Conv_rgb, Conv_depth, SECBA (the paper trains these fully)
    "projector",  # image tokens -> LLM width
    "llm",  # the LLM's base weights (frozen under LoRA fine-tuning)
    "lora",  # LoRA factors of the LLM
    "heads",  # 3D Query heads
    "query",  # the learnable 3D Query embedding
)
VOCAB_SIZE = 263  # ByteTokenizer: 256 bytes + 7 special tokens (model/network/tokenizer.py)
# Bytes of the fixed chat frame around the user's text: "USER: " + text + "\nASSISTANT: ".
PROMPT_FRAME_BYTES = len("USER: \nASSISTANT: ")


# Loss weights added after the first cards were written: filled in when a config lacks them.
OPTIONAL_LOSS_WEIGHTS: dict[str, float] = {"dense": 1.0, "select": 0.5}


@dataclass
class LLMI3DConfig:
    name: str = "tiny"

    # --- image encoder (section 2.1) ---
    hr_size: int = 64  # side of the square letterboxed canvas the HR ConvNeXt sees, px
    lr_size: int = 32  # side of the square letterboxed canvas the LR ViT sees, px
    convnext_dims: tuple[int, ...] = (16, 32)  # channels per ConvNeXt stage
    convnext_depths: tuple[int, ...] = (1, 1)  # blocks per ConvNeXt stage
    vit_patch: int = 8
    vit_dim: int = 32
    vit_depth: int = 1
    vit_heads: int = 2
    secba_heads: int = 2

    # --- LLM (section 2.2) ---
    vocab_size: int = VOCAB_SIZE
    n_layer: int = 2
    n_head: int = 2
    n_embd: int = 64
    mlp: str = "swiglu"
    max_seq_len: int = 2304  # RoPE table length; must hold image slots + prompt + answer
    max_text_bytes: int = 2000  # longest user text (UTF-8 bytes) the service accepts
    max_new_tokens: int = 128  # generation budget; the Text3D box text needs ~100 bytes

    # --- LoRA (section 2.5; paper r=64, alpha=16) ---
    lora_rank: int = 4  # 0 = no adapters
    lora_alpha: float = 16.0
    lora_dropout: float = 0.0
    lora_targets: tuple[str, ...] = ("q", "k", "v", "o")
    # Which parameter groups train (see TRAINABLE_PARTS). The random-init variants train
    # everything; the paper-scale variant trains LoRA + fusion + projector + heads + query.
    trainable: tuple[str, ...] = TRAINABLE_PARTS

    # --- geometry (section 2.3): the virtual camera of virtual depth ---
    virtual_fx: float = 720.0  # focal length of the virtual camera, px
    virtual_width: float = 1280.0  # image width of the virtual camera, px
    depth_prior: float = 10.0  # metres; the depth head predicts log(d / depth_prior)
    size_prior: tuple[float, float, float] = (1.5, 1.5, 1.5)  # (L, H, W) m; log-size residual
    height_prior: float = 0.15  # projected 2D height / canvas height the h head starts at
    # Below this projected height (canvas px) h is too small to trust and Z = Z1 alone.
    min_height_px: float = 1.0

    # --- ablation switches (section 2.6) ---
    use_hr_branch: bool = True  # False: image tokens = T_vit (no ConvNeXt, no depth map)
    use_depth_branch: bool = True  # False: no Conv_spatial/Conv_depth, F_sl = F_rgb
    use_secba: bool = True  # False: T_vit + linear(F_sl pooled to the ViT grid)
    depth_mode: str = "virtual+height"
    rotation: str = "6d_allocentric"
    box_decoding: str = "query"  # "text": the Text3D baseline writes the box as digits
    # Our addition (not in the paper): before the heads, the 3D Query's F_3D cross-attends over
    # the spatial map (F_spatial_local, or the ViT grid without the HR branch); (u, v) is the
    # attention's soft-argmax plus an offset and d_v reads M_depth where it attends. Small models
    # trained from scratch on CPU do not learn to localise through the LLM alone (see
    # docs/RESULTS.md); False gives the paper's plain MLP heads on F_3D.
    query_readout: bool = True
    readout_dim: int = 64  # width of the readout's query/key space
    # Our addition on top of the readout: a CenterNet-style dense head predicts every head-space
    # quantity at every cell of the spatial map and is supervised at the centre cell of *every*
    # object in the scene; the readout's attention (trained with a cross-entropy "select" loss
    # towards the prompted object's cell) reads those predictions out, and the MLPs on F_3D add a
    # residual. Language picks the object, the dense map measures it (docs/RESULTS.md).
    dense_heads: bool = False
    # Which cells an object supervises: "center" (its projected centre's cell) or "box" (the
    # cells in the inner part of its 2D box, as FCOS; far more supervision per object).
    dense_assign: str = "center"
    # How the attention reads the dense maps: 0 averages them under the whole softmax (a split
    # attention blends two objects into a box between them); k > 0 keeps only the (2k+1)² cells
    # around the attention's peak, renormalised, so the box is the peak object's.
    dense_window: int = 0
    # Inference: a box prompt restricts the 3D Query's read-out to the cells of the spatial map
    # inside the prompt box (its attention is masked outside), so the heads read the prompted
    # object (issue 14). No weight changes; `Grounder.reconfigure(query_region=...)`.
    query_region: bool = False
    # The dense heads see where each cell looks and the whole scene: the camera ray of the cell
    # centre ((u - cx) / fx, (v - cy) / fy on the canvas) and the map's mean feature (the
    # horizon, the ground) beside the local features. Ground contact against the horizon is a
    # depth cue that a translation-invariant conv cannot read.
    dense_context: bool = False
    # A cuboid turned 180° about its own vertical axis is the same box and renders the same, so
    # the rotation L1 takes the smaller of the target and its flip (6D rotations only; Euler
    # angles keep the plain L1). Without it the regression averages the two and yaw stalls.
    rotation_flip_symmetric: bool = True

    # --- loss weights (section 2.5: L1 on heads and the depth map, CE on text) ---
    loss_weights: dict[str, float] = field(
        default_factory=lambda: {
            "uv": 1.0,
            "depth": 1.0,
            "size": 1.0,
            "rotation": 1.0,
            "height": 1.0,
            "xyz": 1.0,
            "depth_map": 0.5,  # auxiliary: shapes F_spatial, the box comes from the heads
            "text": 1.0,
            "dense": 1.0,  # dense heads: L1 at every object's centre cell
            "select": 0.5,  # dense heads: cross-entropy of the readout's attention
        }
    )

    seed: int = 0

    # --- pretrained parts (model/loaders): local folders, read when the model is built ---
    # A Hugging Face LLaVA-1.5 folder: its CLIP tower becomes the LR branch, its projector and
    # LLaMA the projector and LLM, its tokenizer the tokenizer; its shapes replace the numbers
    # above. None: every part starts from the seeded random init.
    base: str | None = None
    # ConvNeXt weights for the HR branch (an HF ConvNextModel folder or a .safetensors file in
    # timm / OpenCLIP / original naming); None: a random ConvNeXt of convnext_dims/depths.
    hr_base: str | None = None

    # --- derived in __post_init__ ---
    n_img_tokens: int = field(init=False)  # (lr_size / vit_patch)²: SECBA tokens = image slots
    hr_stride: int = field(init=False)  # HR feature stride: 4 (stem) · 2^(stages-1)
    hr_grid: int = field(init=False)  # side of F_local and M_depth
    prompt_budget: int = field(init=False)  # tokens left for history + prompt text

    def __post_init__(self) -> None:
        self.convnext_dims = tuple(self.convnext_dims)
        self.convnext_depths = tuple(self.convnext_depths)
        self.lora_targets = tuple(self.lora_targets)
        self.trainable = tuple(self.trainable)
        self.size_prior = tuple(float(s) for s in self.size_prior)  # type: ignore[assignment]
        # Cards written before the dense heads have no "dense"/"select" weights.
        self.loss_weights = {**OPTIONAL_LOSS_WEIGHTS, **dict(self.loss_weights)}
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty str, got {self.name!r}")
        for key in (
            "hr_size",
            "lr_size",
            "vit_patch",
            "vit_dim",
            "vit_depth",
            "vit_heads",
            "secba_heads",
            "readout_dim",
            "vocab_size",
            "n_layer",
            "n_head",
            "n_embd",
            "max_seq_len",
            "max_text_bytes",
            "max_new_tokens",
        ):
            _check_positive_int(key, getattr(self, key))
        if not self.convnext_dims or len(self.convnext_dims) != len(self.convnext_depths):
            raise ValueError(
                "convnext_dims and convnext_depths must be non-empty and equally long, got "
                f"{self.convnext_dims} and {self.convnext_depths}"
            )
        for d in (*self.convnext_dims, *self.convnext_depths):
            _check_positive_int("convnext dims/depths", d)
        if self.lr_size % self.vit_patch:
            raise ValueError(
                f"lr_size {self.lr_size} must be a multiple of vit_patch {self.vit_patch}"
            )
        self.hr_stride = 4 * 2 ** (len(self.convnext_dims) - 1)
        if self.hr_size % self.hr_stride:
            raise ValueError(
                f"hr_size {self.hr_size} must be a multiple of the ConvNeXt stride {self.hr_stride}"
            )
        self.hr_grid = self.hr_size // self.hr_stride
        for dim_key, heads_key in (
            ("vit_dim", "vit_heads"),
            ("vit_dim", "secba_heads"),
            ("n_embd", "n_head"),
        ):
            if getattr(self, dim_key) % getattr(self, heads_key):
                raise ValueError(
                    f"{dim_key}={getattr(self, dim_key)} must be divisible by "
                    f"{heads_key}={getattr(self, heads_key)}"
                )
        if (self.n_embd // self.n_head) % 2:
            raise ValueError(
                f"head size n_embd/n_head={self.n_embd // self.n_head} must be even (RoPE)"
            )
        if self.mlp not in MLP_KINDS:
            raise ValueError(f"mlp must be one of {MLP_KINDS}, got {self.mlp!r}")
        if (
            isinstance(self.lora_rank, bool)
            or not isinstance(self.lora_rank, int)
            or self.lora_rank < 0
        ):
            raise ValueError(f"lora_rank must be an int >= 0, got {self.lora_rank!r}")
        _check_positive_float("lora_alpha", self.lora_alpha)
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"lora_dropout must be in [0, 1), got {self.lora_dropout!r}")
        if self.lora_rank > 0 and not self.lora_targets:
            raise ValueError("lora_targets must name at least one layer when lora_rank > 0")
        bad = [p for p in self.trainable if p not in TRAINABLE_PARTS]
        if bad:
            raise ValueError(f"unknown trainable parts {bad}; known: {TRAINABLE_PARTS}")
        if "lora" in self.trainable and self.lora_rank == 0:
            raise ValueError("trainable includes 'lora' but lora_rank=0 (no adapters)")
        for key in ("virtual_fx", "virtual_width", "depth_prior", "height_prior", "min_height_px"):
            _check_positive_float(key, getattr(self, key))
        if len(self.size_prior) != 3:
            raise ValueError(f"size_prior must be (L, H, W), got {self.size_prior}")
        for s in self.size_prior:
            _check_positive_float("size_prior", s)
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"depth_mode must be one of {DEPTH_MODES}, got {self.depth_mode!r}")
        if self.rotation not in ROTATION_MODES:
            raise ValueError(f"rotation must be one of {ROTATION_MODES}, got {self.rotation!r}")
        if self.dense_assign not in ("center", "box"):
            raise ValueError(f"dense_assign must be 'center' or 'box', got {self.dense_assign!r}")
        if not isinstance(self.query_region, bool):
            raise ValueError(f"query_region must be a bool, got {self.query_region!r}")
        if isinstance(self.dense_window, bool) or not isinstance(self.dense_window, int):
            raise ValueError(f"dense_window must be an int, got {self.dense_window!r}")
        if self.dense_window < 0:
            raise ValueError(f"dense_window must be >= 0, got {self.dense_window}")
        if self.box_decoding not in BOX_DECODINGS:
            raise ValueError(
                f"box_decoding must be one of {BOX_DECODINGS}, got {self.box_decoding!r}"
            )
        flags = (
            "use_hr_branch",
            "use_depth_branch",
            "use_secba",
            "query_readout",
            "dense_heads",
            "dense_context",
            "rotation_flip_symmetric",
        )
        for flag in flags:
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{flag} must be a bool, got {getattr(self, flag)!r}")
        if self.dense_context and not self.dense_heads:
            raise ValueError("dense_context needs dense_heads")
        if self.dense_heads and not (
            self.query_readout
            and self.use_hr_branch
            and self.box_decoding == "query"
            and self.depth_mode != "direct_xyz"
        ):
            raise ValueError(
                "dense_heads needs query_readout, the HR branch, box_decoding='query' and a "
                f"depth_mode other than direct_xyz (got query_readout={self.query_readout}, "
                f"use_hr_branch={self.use_hr_branch}, box_decoding={self.box_decoding!r}, "
                f"depth_mode={self.depth_mode!r})"
            )
        head_losses = ("uv", "depth", "size", "rotation", "height", "xyz")
        known_losses = {*head_losses, "depth_map", "text", *OPTIONAL_LOSS_WEIGHTS}
        unknown = set(self.loss_weights) - known_losses
        missing = known_losses - set(self.loss_weights)
        if unknown or missing:
            raise ValueError(
                f"loss_weights must have exactly {sorted(known_losses)}; "
                f"unknown {sorted(unknown)}, missing {sorted(missing)}"
            )
        for key, w in self.loss_weights.items():
            if not (isinstance(w, int | float) and math.isfinite(w) and w >= 0):
                raise ValueError(f"loss weight {key!r} must be finite and >= 0, got {w!r}")
        self.n_img_tokens = (self.lr_size // self.vit_patch) ** 2
        # <bos> + image slots + chat frame + (<pos>, <query>) + the generated answer.
        fixed = 1 + self.n_img_tokens + PROMPT_FRAME_BYTES + 2 + self.max_new_tokens
        self.prompt_budget = self.max_seq_len - fixed
        if self.max_text_bytes > self.prompt_budget:
            raise ValueError(
                f"max_text_bytes={self.max_text_bytes} does not fit "
                f"max_seq_len={self.max_seq_len}: "
                f"{fixed} positions go to <bos>, {self.n_img_tokens} image slots, the chat frame, "
                f"<pos>/<query> and {self.max_new_tokens} new tokens, leaving {self.prompt_budget}"
            )
        for key in ("base", "hr_base"):
            value = getattr(self, key)
            if value is not None and (not isinstance(value, str) or not value):
                raise ValueError(f"{key} must be a folder/file path or None, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")

    @property
    def head_size(self) -> int:
        return self.n_embd // self.n_head

    @property
    def rotation_dim(self) -> int:
        """Width of the rotation head: 6 (two rows of R) or 3 (yaw, pitch, roll)."""
        return 3 if self.rotation == "euler" else 6

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the init fields (derived fields are recomputed on load)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.init:
                value = getattr(self, f.name)
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LLMI3DConfig:
        if not isinstance(data, dict):
            raise ValueError(f"config must be a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}")
        return cls(**data)

    @classmethod
    def from_name(cls, name: str, **overrides: Any) -> LLMI3DConfig:
        """A registered variant, optionally with some fields replaced."""
        if name not in CONFIGS:
            raise ValueError(f"unknown model config {name!r}; known: {sorted(CONFIGS)}")
        data = CONFIGS[name]().to_dict()
        data.update(overrides)
        return cls.from_dict(data)

    @classmethod
    def from_file(cls, path: str | Path) -> LLMI3DConfig:
        """A config from a JSON file: either the config dict or a model card with a "config" key."""
        data = json.loads(Path(path).read_text())
        if isinstance(data, dict) and isinstance(data.get("config"), dict):
            data = data["config"]
        return cls.from_dict(data)

    def replace(self, **changes: Any) -> LLMI3DConfig:
        """A checked copy with some fields changed (derived fields recomputed)."""
        data = self.to_dict()
        data.update(changes)
        return type(self).from_dict(data)


def _check_positive_int(key: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{key} must be a positive int, got {value!r}")


def _check_positive_float(key: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{key} must be a finite number, got {value!r}")
    if value <= 0:
        raise ValueError(f"{key} must be > 0, got {value!r}")


CONFIGS: dict[str, Callable[[], LLMI3DConfig]] = {}


def register_config(fn: Callable[[], LLMI3DConfig]) -> Callable[[], LLMI3DConfig]:
    """Register a variant under its config's `name` (timm `@register_model` style)."""
    name = fn().name
    if name in CONFIGS:
        raise ValueError(f"config {name!r} is registered twice")
    CONFIGS[name] = fn
    return fn


@register_config
def tiny() -> LLMI3DConfig:
    return LLMI3DConfig(name="tiny")


def _small_numbers() -> dict[str, Any]:
    return {
        "hr_size": 192,
        "lr_size": 96,
        "convnext_dims": (32, 64, 128),
        "convnext_depths": (1, 2, 2),
        "vit_patch": 16,  # 6×6 = 36 image tokens
        "vit_dim": 192,
        "vit_depth": 4,
        "vit_heads": 4,
        "secba_heads": 4,
        "n_layer": 4,
        "n_head": 4,
        "n_embd": 192,
        "lora_rank": 16,
        "lora_alpha": 16.0,
    }


@register_config
def small() -> LLMI3DConfig:
    return LLMI3DConfig(name="small", **_small_numbers())


@register_config
def default() -> LLMI3DConfig:
    # The shipped checkpoint's numbers (model/checkpoints/default.json records the same):
    # smaller than `small`, whose 6-12 s batch-16 training steps did not fit a CPU budget
    # (docs/RESULTS.md). 16×16 F_spatial_local cells for the 3D Query readout and the dense
    # heads at 128 px.
    return LLMI3DConfig(
        name="default",
        hr_size=128,
        lr_size=64,
        convnext_dims=(32, 64),
        convnext_depths=(1, 2),
        vit_patch=16,  # 4×4 = 16 image tokens
        vit_dim=96,
        vit_depth=2,
        vit_heads=4,
        secba_heads=4,
        n_layer=2,
        n_head=4,
        n_embd=128,
        lora_rank=8,
        lora_alpha=16.0,
        dense_heads=True,
        dense_assign="box",
        dense_window=1,
        query_region=True,
    )


@register_config
def llmi3d_7b() -> LLMI3DConfig:
    return LLMI3DConfig(
        name="llmi3d-7b",
        query_readout=False,  # the paper's plain MLP heads on F_3D
        hr_size=768,  # ConvNeXt-L HR branch at 768 px
        lr_size=336,  # CLIP ViT-L/14 at 336 px: 24×24 = 576 tokens
        convnext_dims=(192, 384, 768, 1536),  # ConvNeXt-L
        convnext_depths=(3, 3, 27, 3),
        vit_patch=14,
        vit_dim=1024,
        vit_depth=24,
        vit_heads=16,
        secba_heads=16,
        vocab_size=32000,  # LLaMA-2 tokenizer (through the Hugging Face adapter)
        n_layer=32,
        n_head=32,
        n_embd=4096,
        max_seq_len=4096,
        lora_rank=64,
        lora_alpha=16.0,
        lora_dropout=0.05,
        trainable=("lora", "encoder_fusion", "projector", "heads", "query"),
    )
