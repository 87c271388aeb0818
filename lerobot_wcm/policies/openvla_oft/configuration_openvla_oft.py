"""`openvla_oft` config: OpenVLA-OFT (Kim et al. 2025) as a LeRobot policy.

The architecture defaults are the official LIBERO checkpoints' (DINOv2-reg4 + SigLIP towers,
Llama-2-7B, chunk 8); the action and proprio sizes come from the features (LIBERO: 7 and 8).
Loading an official checkpoint (`--policy.oft_checkpoint=<hub id or folder>`) overwrites the LLM
and tower fields with the ones in its `config.json`, so they only matter for tiny test models and
for saved policies.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

ACTION_HEADS = ("l1", "tokens")


@PreTrainedConfig.register_subclass("openvla_oft")
@dataclass
class OpenVLAOFTConfig(PreTrainedConfig):
    # An official OpenVLA-OFT checkpoint (Hub id, e.g. moojink/openvla-7b-oft-finetuned-libero-spatial,
    # or a local folder in the same layout), loaded when the policy is built. None: random weights.
    oft_checkpoint: str | None = None
    oft_revision: str | None = None
    # The `dataset_statistics.json` entry for proprio normalisation and action un-normalisation
    # (e.g. libero_spatial_no_noops). None: the training dataset's own q01/q99 statistics.
    unnorm_key: str | None = None
    # Tokenizer (Hub id or folder); None: the checkpoint's own.
    tokenizer_name: str | None = None
    tokenizer_max_length: int = 64
    # Llama-2's "▁" (29871): the official prompts end with it at training time. None: not appended.
    empty_token_id: int | None = 29871
    # The token after the action placeholders (Llama's </s>): it was there at training time.
    stop_token_id: int = 2

    # "l1": the OFT MLPResNet head (regression, AWR-trainable). "tokens": 256 action bins as the last
    # tokens of the vocabulary, decoded in parallel (gives log-probs, for PPO).
    action_head: str = "l1"
    n_action_bins: int = 256
    # End (exclusive) of the vocabulary's action-bin range: the tokenizer's vocab size (Llama-2: 32000,
    # the model's 32064 minus its padding). None: the LLM vocab size.
    action_vocab_end: int | None = 32000
    sampling_temperature: float = 1.0

    chunk_size: int = 8
    n_action_steps: int = 8
    head_hidden_dim: int | None = None  # MLPResNet width; None: the LLM width
    head_num_blocks: int = 2

    # Vision: featurizer (DINOv2, ImageNet norm) then fused featurizer (SigLIP, 0.5/0.5 norm).
    timm_model_ids: list[str] = field(
        default_factory=lambda: ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"]
    )
    # Extra timm.create_model kwargs per tower (tiny test towers: embed_dim, depth, num_heads, patch_size).
    timm_overrides: list[dict[str, Any]] = field(default_factory=lambda: [{}, {}])
    image_size: int = 224
    # Center crop (area fraction) at inference, for checkpoints trained with random-crop augmentation.
    center_crop_scale: float | None = None
    # FiLM (OFT+): per-block scale/shift of both towers from the mean language embedding. New layers,
    # zero-initialised (identity): the official FiLM checkpoints' layout is not read.
    use_film: bool = False
    # Resize camera images to image_size in the processor; False refuses other sizes.
    resize_images: bool = False

    # Llama backbone (Llama-2-7B as the official checkpoints pad it; read from config.json on load).
    llm_hidden_size: int = 4096
    llm_intermediate_size: int = 11008
    llm_num_layers: int = 32
    llm_num_heads: int = 32
    llm_num_kv_heads: int = 32
    llm_vocab_size: int = 32064
    # HF LlamaConfig's default, which the official model runs with when its text_config omits the field.
    llm_rms_norm_eps: float = 1e-6
    llm_max_position_embeddings: int = 2048
    llm_rope_theta: float = 10000.0
    pad_token_id: int = 32000

    dtype: str = "float32"  # "bfloat16" on GPUs for the 7B model
    # LoRA rank on the LLM's projections (peft); 0: full fine-tuning. The official recipe uses 32.
    lora_rank: int = 0
    lora_alpha: int | None = None  # None: min(rank, 16), as the official fine-tuning script does
    lora_dropout: float = 0.0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # the processor's dual normalisation does this
            "STATE": NormalizationMode.QUANTILES,  # OFT's BOUNDS_Q99
            "ACTION": NormalizationMode.QUANTILES,
        }
    )

    optimizer_lr: float = 5e-4
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 0
    scheduler_decay_steps: int = 100_000
    scheduler_decay_lr: float = 5e-5

    def __post_init__(self):
        super().__post_init__()
        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) > chunk_size ({self.chunk_size})")
        if len(self.timm_model_ids) != 2 or len(self.timm_overrides) != 2:
            raise ValueError(
                "OpenVLA-OFT fuses exactly two towers: timm_model_ids and timm_overrides need 2 entries"
            )

    @property
    def action_dim(self) -> int:
        return self.output_features[ACTION].shape[0]

    @property
    def proprio_dim(self) -> int | None:
        state = self.input_features.get(OBS_STATE)
        return state.shape[0] if state is not None else None

    @property
    def camera_keys(self) -> list[str]:
        return list(self.image_features)

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("openvla_oft needs at least one camera (a VISUAL input feature)")
        if ACTION not in self.output_features:
            raise ValueError("openvla_oft needs an action output feature (its size is the head's action_dim)")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
