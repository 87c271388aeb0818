"""Configuration of the World Critic Model, registered as the LeRobot reward-model type `wcm`."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode
from lerobot.configs.rewards import RewardModelConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig

from lerobot_wcm.critic.value_head import VALUE_HEADS
from lerobot_wcm.data.returns import ReturnDefinition

VISION_ENCODERS = ("cnn", "vit", "hf", "vla_prefix")
# Encoders whose frozen features `lerobot-wcm cache-latents` can store.
CACHEABLE_ENCODERS = ("hf", "vla_prefix")
VLA_POOLINGS = ("mean", "per_camera")
TRUNKS = ("transformer", "frame_stack", "hf_lm")
SIGREG_TARGETS = ("z", "h")


@RewardModelConfig.register_subclass("wcm")
@dataclass
class WCMConfig(RewardModelConfig):
    """World Critic Model: a value function over the last K observations and the instruction,
    trained jointly with an action-conditioned next-latent predictor.

    Ablations are configurations: `n_obs_steps=1, lambda_pred=0` is a single-frame critic and
    `lambda_pred=0` alone is the history transformer without world prediction, and
    `trunk="frame_stack"` the frame-stack MLP critic.
    """

    # --- History ---
    # K: frames the critic reads (o_{t-K+1..t}). The paper found 3 best (second-order dynamics).
    n_obs_steps: int = 3
    # L: consecutive target frames per training sample. Each frame of a chunk is decoded and
    # encoded once and serves as the last frame of its own K-window, instead of K+1 frames
    # decoded per window; 1 is the plain per-window sample. The chunk's last target also has its
    # successor in the sample, so a sample holds L world-prediction targets and L+1 value targets.
    chunk_size: int = 8

    # --- Observation encoder (each frame on its own -> z in R^dim_model) ---
    # "cnn" or "vit": small encoders trained from scratch (fast on a CPU); "hf": any Hugging Face
    # vision tower (ViT, DINOv2, SigLIP, CLIP) loaded with from_pretrained; "vla_prefix": a LeRobot
    # π0 / π0.5 / SmolVLA policy's own prefix (its image and language tokens through its VLM, with its own
    # preprocessing), the features the on-policy critic reads.
    vision_encoder: str = "cnn"
    # Hub id or local path of the tower, for vision_encoder="hf".
    vision_pretrained_name: str | None = None
    # None: frozen for "vla_prefix", trained for every other encoder.
    freeze_vision_encoder: bool | None = None
    # For vision_encoder="vla_prefix": the π0 / π0.5 / SmolVLA checkpoint (Hub id or folder) and revision.
    # In this mode the instruction reaches the critic inside the prefix (no text conditioner), and
    # so does the state where the policy reads it (π0.5's prompt), unnormalised by the critic.
    vla_path: str | None = None
    vla_revision: str | None = None
    # "mean": one latent per frame, the mean over the prefix's image and language tokens (RLinf's
    # π0.5 critic); "per_camera": each camera's image-token mean, fused like towers' cameras.
    vla_pooling: str = "mean"
    # Filled when the critic is created: the fingerprint of the VLA it reads (weights and
    # preprocessing). A critic whose vla_path later gives another fingerprint is refused.
    vla_fingerprint: str | None = None
    # Images are resized to this square size before encoding (None keeps the dataset's size;
    # "hf" towers always use their own image size).
    image_size: int | None = None
    # Camera keys to read; None means every visual feature of the dataset.
    image_features: list[str] | None = None
    # Add `observation.state` (projected) to the frame latent when the dataset has it, and
    # likewise `observation.environment_state` (objects, goal: LeRobot's FeatureType.ENV).
    use_state: bool = True
    # Camera key -> latent column, filled when training on a `lerobot-wcm cache-latents` copy
    # (the frozen tower's features are read instead of the images). Not set by hand.
    latent_features: dict[str, str] | None = None
    cnn_channels: tuple[int, ...] = (32, 64, 128, 128)
    vit_patch_size: int = 8
    vit_n_layers: int = 2

    # --- Language ---
    # A CLIP text encoder (frozen; frames cross-attend to its token features through a learned
    # adapter). None uses a learned embedding per task string instead, which is the honest
    # choice offline or with a fixed task set.
    text_encoder: str | None = "openai/clip-vit-base-patch32"
    text_max_length: int = 32
    # Task strings seen in training (filled from the dataset); the task-embedding table's rows.
    tasks: list[str] = field(default_factory=list)

    # --- Trunk and heads ---
    # "transformer": the causal history trunk; "frame_stack": the K latents concatenated into an
    # MLP (the frame-stack baseline of the paper's ablations); "hf_lm": a pretrained causal LM
    # (e.g. google/gemma-3-270m) over the K frames, its width projected from and to dim_model
    # (n_layers, n_heads and dim_feedforward then only size the rest of the critic).
    trunk: str = "transformer"
    # Hub id or local folder of the LM, for trunk="hf_lm" (loaded with transformers' AutoModel;
    # the base decoder, or the text decoder of a multimodal checkpoint).
    trunk_pretrained_name: str | None = None
    # hf_lm: keep the LM's weights fixed (and the LM in eval mode); the projections still train.
    freeze_trunk: bool = False
    # hf_lm: > 0 trains LoRA adapters of this rank on the LM's attention projections (the LM itself
    # frozen); needs peft (`pip install 'lerobot_policy_wcm[lora]'`). 0 trains the whole LM (or,
    # with freeze_trunk, none of it).
    trunk_lora_rank: int = 0
    # LoRA's alpha (the adapters' scale is alpha / rank); None means 2 * rank.
    trunk_lora_alpha: float | None = None
    dim_model: int = 128
    n_heads: int = 4
    n_layers: int = 2
    dim_feedforward: int = 512
    dropout: float = 0.0
    value_hidden_dim: int = 256
    # "mse": V regresses the normalised return; "categorical": a distribution over `value_bins`
    # values spanning [-1, 1], trained with a two-hot cross-entropy (π*0.6); V is its expectation.
    value_head: str = "mse"
    value_bins: int = 201
    action_hidden_dim: int = 128
    world_n_blocks: int = 2
    # Start the FiLM gates mostly closed, so the world head begins at "next = current".
    world_gate_bias_init: float = -2.0

    # --- Losses: L = L_value + lambda_pred * L_pred + eta_sigreg * L_SIGReg ---
    lambda_pred: float = 0.4
    eta_sigreg: float = 0.01
    # Where SIGReg acts: "z" (frame latents, as in the paper) or "h" (trunk outputs, as in the
    # official code).
    sigreg_on: str = "z"
    sigreg_num_directions: int = 1024
    sigreg_num_knots: int = 17
    sigreg_t_max: float = 3.0

    # --- Return definition: copied from the labelled dataset (meta/wcm_returns.json) when a
    # critic is created, so every checkpoint can map its values back to raw returns. ---
    return_definition: ReturnDefinition | None = None
    # The dataset the critic was trained on (for its model card).
    dataset_repo_id: str | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            # observation.environment_state (FeatureType.ENV): NormalizerProcessorStep leaves a
            # type missing from the map unnormalised, so it must be listed to be standardised.
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    # --- Training presets ---
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 100_000
    scheduler_decay_lr: float = 3e-5

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps (K) must be >= 1, got {self.n_obs_steps}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size (L) must be >= 1, got {self.chunk_size}")
        if self.vision_encoder not in VISION_ENCODERS:
            raise ValueError(f"vision_encoder must be one of {VISION_ENCODERS}, got {self.vision_encoder!r}")
        if self.vision_encoder == "hf" and not self.vision_pretrained_name:
            raise ValueError("vision_encoder='hf' needs --reward_model.vision_pretrained_name=<hub id or path>")
        if self.freeze_vision_encoder is None:
            self.freeze_vision_encoder = self.vision_encoder == "vla_prefix"
        if self.vision_encoder == "vla_prefix":
            if not self.vla_path:
                raise ValueError("vision_encoder='vla_prefix' needs --reward_model.vla_path=<π0 / π0.5 / SmolVLA checkpoint: hub id or path>")
            if self.vla_pooling not in VLA_POOLINGS:
                raise ValueError(f"vla_pooling must be one of {VLA_POOLINGS}, got {self.vla_pooling!r}")
            # The instruction is inside the prefix, and the policy normalises the state it reads itself.
            self.text_encoder = None
            self.normalization_mapping = {**self.normalization_mapping, "STATE": NormalizationMode.IDENTITY}
        if self.latent_features and (self.vision_encoder not in CACHEABLE_ENCODERS or not self.freeze_vision_encoder):
            raise ValueError(
                f"Cached latents (latent_features) need a frozen vision_encoder in {CACHEABLE_ENCODERS} "
                "(freeze_vision_encoder=true)."
            )
        if self.trunk not in TRUNKS:
            raise ValueError(f"trunk must be one of {TRUNKS}, got {self.trunk!r}")
        self._check_trunk()
        if self.value_head not in VALUE_HEADS:
            raise ValueError(f"value_head must be one of {VALUE_HEADS}, got {self.value_head!r}")
        if self.value_bins < 2:
            raise ValueError(f"value_bins must be >= 2 (the categorical head's support), got {self.value_bins}")
        if self.sigreg_on not in SIGREG_TARGETS:
            raise ValueError(f"sigreg_on must be one of {SIGREG_TARGETS}, got {self.sigreg_on!r}")
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model ({self.dim_model}) must be divisible by n_heads ({self.n_heads})")
        if self.lambda_pred < 0 or self.eta_sigreg < 0:
            raise ValueError("lambda_pred and eta_sigreg must be >= 0")

    def _check_trunk(self) -> None:
        if self.trunk == "hf_lm" and not self.trunk_pretrained_name:
            raise ValueError(
                "trunk='hf_lm' needs --reward_model.trunk_pretrained_name=<hub id or folder of a causal LM, "
                "e.g. google/gemma-3-270m>"
            )
        if self.trunk != "hf_lm":
            # The pretrained-LM settings on another trunk would be ignored silently.
            defaults = {"trunk_pretrained_name": None, "freeze_trunk": False, "trunk_lora_rank": 0, "trunk_lora_alpha": None}
            set_lm = [name for name, default in defaults.items() if getattr(self, name) != default]
            if set_lm:
                raise ValueError(f"{', '.join(set_lm)} only apply to trunk='hf_lm' (this critic's trunk is {self.trunk!r}).")
        if self.trunk_lora_rank < 0:
            raise ValueError(f"trunk_lora_rank must be >= 0 (0: no LoRA), got {self.trunk_lora_rank}")
        if self.trunk_lora_rank > 0 and self.freeze_trunk:
            raise ValueError(
                "trunk_lora_rank > 0 already freezes the LM and trains only its LoRA adapters; freeze_trunk=true "
                "would freeze those too. Set one of them."
            )
        if self.trunk_lora_alpha is not None and (self.trunk_lora_rank == 0 or self.trunk_lora_alpha <= 0):
            raise ValueError(f"trunk_lora_alpha ({self.trunk_lora_alpha}) needs trunk_lora_rank > 0 and must be > 0")

    # Delta indices of a training chunk: K-1 frames of history, the L targets t..t+L-1, and
    # t+L (the last target's successor, the world head's target); one action per frame but the
    # last. LeRobot pads across episode boundaries and marks it in *_is_pad.
    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, self.chunk_size + 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def camera_keys(self) -> list[str]:
        if self.image_features is not None:
            return list(self.image_features)
        return [k for k, f in self.input_features.items() if f.type is FeatureType.VISUAL]

    @property
    def state_key(self) -> str | None:
        """The state the critic reads: projected into each frame latent, or handed to the VLA
        (whatever use_state says, since the policy decides whether its prefix reads it)."""
        key = "observation.state"
        wanted = self.use_state or self.vision_encoder == "vla_prefix"
        return key if wanted and key in self.input_features else None

    @property
    def env_state_key(self) -> str | None:
        """The environment state the critic projects into each frame latent, as it does the state.

        Only when the dataset has it (so critics trained without it load unchanged) and not for a
        VLA prefix, which reads only what its policy reads.
        """
        key = "observation.environment_state"
        wanted = self.use_state and self.vision_encoder != "vla_prefix"
        return key if wanted and key in self.input_features else None

    @property
    def observation_keys(self) -> list[str]:
        """Every per-frame input the critic reads: the cameras, then the state, then the env state."""
        vectors = [k for k in (self.state_key, self.env_state_key) if k is not None]
        return self.camera_keys + vectors

    @property
    def action_dim(self) -> int:
        return self.input_features["action"].shape[0]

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

    def validate_features(self) -> None:
        if not self.camera_keys and self.state_key is None and self.env_state_key is None:
            raise ValueError(
                "WCM needs at least one camera (observation.images.*), observation.state or "
                "observation.environment_state."
            )
        missing = [k for k in self.camera_keys if k not in self.input_features]
        if missing:
            raise ValueError(
                f"Camera keys {missing} are not in the dataset's features {sorted(self.input_features)}. "
                "Fix --reward_model.image_features."
            )
        if "action" not in self.input_features:
            raise ValueError("WCM's world head needs an `action` feature in the dataset.")
