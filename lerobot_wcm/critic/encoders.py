"""Observation encoders: each frame on its own -> a latent z in R^dim_model.

Three kinds sit behind one interface (`forward(images [N, C, H, W] in [0, 1]) -> [N, dim]`): a
small CNN or ViT trained from scratch, and any Hugging Face vision tower. The π0 / π0.5 / SmolVLA prefix
(`lerobot_wcm.critic.vla_prefix`) reads a whole frame (cameras, instruction, state) at once.
`ObservationEncoder` fuses the cameras (with a per-camera embedding) and adds the projected state
and environment state; with no camera, the frame latent is the projected vectors alone.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.fingerprint import tensors_fingerprint


class CNNEncoder(nn.Module):
    """Strided conv stack with GroupNorm, global average pooling and a linear projection."""

    def __init__(self, in_channels: int, dim: int, channels: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = in_channels
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(8, c), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, dim)

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(self.net(images * 2.0 - 1.0).mean(dim=(2, 3)))


class ViTEncoder(nn.Module):
    """A small ViT: patch embedding, learned positions, a CLS token, pre-norm transformer."""

    def __init__(self, in_channels: int, dim: int, image_size: int, patch_size: int, n_layers: int, n_heads: int):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} must be a multiple of vit_patch_size {patch_size}")
        n_patches = (image_size // patch_size) ** 2
        self.patch = nn.Conv2d(in_channels, dim, patch_size, stride=patch_size)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, n_patches + 1, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(dim, n_heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def forward(self, images: Tensor) -> Tensor:
        tokens = self.patch(images * 2.0 - 1.0).flatten(2).transpose(1, 2)
        tokens = torch.cat([self.cls.expand(len(tokens), -1, -1), tokens], dim=1) + self.pos
        return self.norm(self.blocks(tokens)[:, 0])


class HFVisionTower(nn.Module):
    """A Hugging Face vision tower (ViT, DINOv2, SigLIP, CLIP) loaded with from_pretrained:
    images [N, 3, H, W] in [0, 1] -> pooled features [N, feature_dim].

    Images are resized to the tower's size and normalised with its image processor's mean/std
    (ImageNet's when the checkpoint ships no processor). The pooled output (or the CLS token)
    is the feature. A frozen tower always runs in eval mode, so its features are a pure function
    of the image: what `lerobot-wcm cache-latents` stores.
    """

    def __init__(self, name_or_path: str, freeze: bool):
        super().__init__()
        from transformers import AutoConfig, AutoImageProcessor, AutoModel

        config = AutoConfig.from_pretrained(name_or_path)
        model = AutoModel.from_pretrained(name_or_path)
        # Full CLIP / SigLIP checkpoints hold a text tower too; keep the vision one.
        self.tower = getattr(model, "vision_model", model)
        vision_config = getattr(config, "vision_config", config)
        self.image_size = int(vision_config.image_size)
        self.feature_dim = int(vision_config.hidden_size)
        try:
            processor = AutoImageProcessor.from_pretrained(name_or_path)
            mean, std = processor.image_mean, processor.image_std
        except (OSError, ValueError):
            mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.frozen = freeze
        if freeze:
            self.tower.requires_grad_(False)
            self.tower.eval()

    def train(self, mode: bool = True) -> HFVisionTower:
        super().train(mode)
        if self.frozen:
            self.tower.eval()
        return self

    def forward(self, images: Tensor) -> Tensor:
        if images.shape[-1] != self.image_size or images.shape[-2] != self.image_size:
            images = F.interpolate(images, size=(self.image_size, self.image_size), mode="bilinear", antialias=True)
        pixels = (images - self.mean) / self.std
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            out = self.tower(pixel_values=pixels)
        pooled = getattr(out, "pooler_output", None)
        return out.last_hidden_state[:, 0] if pooled is None else pooled

    def fingerprint(self) -> str:
        """SHA-256 of everything that determines the features: weights, input size, mean/std."""
        extra = [self.image_size, self.mean.flatten().tolist(), self.std.flatten().tolist()]
        return tensors_fingerprint(self.tower.state_dict(), extra)


class HFVisionEncoder(nn.Module):
    """An `HFVisionTower` and a learned projection of its features to dim_model.

    `project` alone is the path for features cached by `lerobot-wcm cache-latents`.
    """

    def __init__(self, name_or_path: str, dim: int, freeze: bool):
        super().__init__()
        self.backbone = HFVisionTower(name_or_path, freeze)
        self.proj = nn.Linear(self.backbone.feature_dim, dim)

    @property
    def feature_dim(self) -> int:
        return self.backbone.feature_dim

    def project(self, features: Tensor) -> Tensor:
        if features.shape[-1] != self.backbone.feature_dim:
            raise ValueError(
                f"Cached latents have {features.shape[-1]} features; this critic's tower gives "
                f"{self.backbone.feature_dim}. Re-run `lerobot-wcm cache-latents` with the critic's encoder."
            )
        return self.proj(features)

    def forward(self, images: Tensor) -> Tensor:
        return self.project(self.backbone(images))


def make_frame_encoder(config: WCMConfig, in_channels: int, image_size: int) -> nn.Module:
    if config.vision_encoder == "cnn":
        return CNNEncoder(in_channels, config.dim_model, config.cnn_channels)
    if config.vision_encoder == "vit":
        return ViTEncoder(
            in_channels, config.dim_model, image_size, config.vit_patch_size, config.vit_n_layers, config.n_heads
        )
    if config.vision_encoder == "hf":
        return HFVisionEncoder(config.vision_pretrained_name, config.dim_model, config.freeze_vision_encoder)
    raise ValueError(f"Unknown vision_encoder {config.vision_encoder!r}")


class ObservationEncoder(nn.Module):
    """Encode every camera of a frame with one shared encoder, fuse them, add the state and the
    environment state (each through its own MLP).

    Fusion is attention pooling: a learned query attends over the camera tokens, each tagged with
    its own token embedding, so the critic knows which view a feature came from. (Summing
    tokens plus embeddings would turn the embeddings into a constant bias.) A VLA prefix reads all
    cameras, the instruction and the state of a frame together and gives one token (mean pooling)
    or one per camera.
    """

    def __init__(self, config: WCMConfig):
        super().__init__()
        self.camera_keys = config.camera_keys
        self.state_key = config.state_key
        self.env_state_key = config.env_state_key
        self.latent_features = config.latent_features
        self.vla = config.vision_encoder == "vla_prefix"
        dim = config.dim_model
        self.encoder: nn.Module | None = None
        if self.camera_keys:
            c, h, w = config.input_features[self.camera_keys[0]].shape
            n_tokens = len(self.camera_keys)
            if self.vla:
                from lerobot_wcm.critic.vla_prefix import VLAPrefixEncoder

                self.encoder = VLAPrefixEncoder(
                    config.vla_path, config.vla_revision, self.camera_keys, config.vla_pooling,
                    config.freeze_vision_encoder, dim,
                )  # fmt: skip
                n_tokens = len(self.encoder.backbone.tokens)
                if self.encoder.backbone.reads_state and self.state_key is None:
                    raise ValueError(f"The VLA at {config.vla_path!r} reads observation.state, which the dataset does not have.")
            else:
                for key in self.camera_keys[1:]:
                    if tuple(config.input_features[key].shape) != (c, h, w):
                        raise ValueError(
                            f"All cameras must share one shape; {key} is {config.input_features[key].shape}, "
                            f"{self.camera_keys[0]} is {(c, h, w)}. Set --reward_model.image_size to resize them."
                        )
                self.encoder = make_frame_encoder(config, c, config.image_size or h)
            self.image_size = config.image_size
            self.camera_embedding = nn.Parameter(torch.randn(n_tokens, dim) * 0.02)
            self.pool_query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
            self.pool = nn.MultiheadAttention(dim, config.n_heads, batch_first=True)
        elif self.vla:
            raise ValueError("vision_encoder='vla_prefix' needs at least one camera the VLA reads.")
        if self.state_key is not None and not self.vla:
            state_dim = config.input_features[self.state_key].shape[0]
            self.state_proj = nn.Sequential(nn.Linear(state_dim, dim), nn.GELU(), nn.Linear(dim, dim))
        if self.env_state_key is not None:  # never set for a VLA prefix (see WCMConfig.env_state_key)
            env_dim = config.input_features[self.env_state_key].shape[0]
            # Its own MLP: objects and goal live on other scales and mean other things than the hand.
            self.env_state_proj = nn.Sequential(nn.Linear(env_dim, dim), nn.GELU(), nn.Linear(dim, dim))

    def cached(self, batch: dict[str, Tensor]) -> bool:
        """Whether the batch holds a latent cache's features instead of the camera images."""
        return self.latent_features is not None and next(iter(self.latent_features.values())) in batch

    def _tokens(self, batch: dict[str, Tensor], tasks: list[str], b: int, t: int) -> Tensor:
        """[B*T, n_tokens, dim] from the cache, the VLA prefix or the per-camera encoder."""
        if self.cached(batch):
            features = torch.stack([batch[k] for k in self.latent_features.values()], dim=2)  # [B, T, n_tok, F]
            return self.encoder.project(features.flatten(0, 1))
        if self.vla:
            keys = [*self.camera_keys, *([self.state_key] if self.state_key else [])]
            frames = {k: batch[k].flatten(0, 1) for k in keys}  # [B*T, ...] per key
            return self.encoder(frames, [task for task in tasks for _ in range(t)])
        images = torch.stack([batch[k] for k in self.camera_keys], dim=2)  # [B, T, n_cam, C, H, W]
        flat = images.flatten(0, 2)
        # Both sides: a non-square input of the right width must be resized too.
        if self.image_size is not None and tuple(flat.shape[-2:]) != (self.image_size, self.image_size):
            flat = F.interpolate(flat, size=(self.image_size, self.image_size), mode="bilinear", antialias=True)
        return self.encoder(flat).view(b * t, len(self.camera_keys), -1)

    def forward(self, batch: dict[str, Tensor], tasks: list[str]) -> Tensor:
        """Latents [B, T, dim] for inputs shaped [B, T, ...] (T frames per sample), one task per sample.

        A camera comes as images or, from a latent cache, as its frozen encoder's features
        [B, T, F] under the columns of `latent_features`; the encoder then does not run.
        """
        parts: list[Tensor] = []
        if self.encoder is not None:
            first = batch[next(iter(self.latent_features.values()))] if self.cached(batch) else batch[self.camera_keys[0]]
            b, t = first.shape[:2]
            tokens = self._tokens(batch, tasks, b, t) + self.camera_embedding
            if tokens.shape[1] == 1:
                fused = tokens[:, 0]
            else:
                fused = self.pool(self.pool_query.expand(len(tokens), -1, -1), tokens, tokens, need_weights=False)[0][:, 0]
            parts.append(fused.view(b, t, -1))
        if self.state_key is not None and not self.vla:
            parts.append(self.state_proj(batch[self.state_key]))
        if self.env_state_key is not None:
            parts.append(self.env_state_proj(batch[self.env_state_key]))
        if not parts:
            raise ValueError(
                "This critic reads no input: give it a camera, observation.state or observation.environment_state."
            )
        # Summed in a fixed order (camera, state, env state): the sum with one or two parts is the
        # same float computation as before the env state existed.
        latent = parts[0]
        for part in parts[1:]:
            latent = latent + part
        return latent
