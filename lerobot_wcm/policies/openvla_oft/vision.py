"""The fused DINOv2 + SigLIP vision backbone and the 3-layer projector of OpenVLA-OFT."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

# Per-tower pixel normalisation: DINOv2 was trained on ImageNet statistics, SigLIP on [-1, 1].
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
TOWER_NORMS = ((IMAGENET_MEAN, IMAGENET_STD), (SIGLIP_MEAN, SIGLIP_STD))


def make_tower(model_id: str, image_size: int, overrides: dict[str, Any]) -> nn.Module:
    """A timm ViT with no classifier, built from its config name only (weights come from the checkpoint)."""
    try:
        import timm
    except ImportError as e:  # optional extra
        raise ImportError("openvla_oft needs timm: pip install 'lerobot_policy_wcm[oft]'") from e
    return timm.create_model(model_id, pretrained=False, num_classes=0, img_size=image_size, **overrides)


class FiLM(nn.Module):
    """Per-block scale and shift of a tower's features from the mean language embedding (OFT+).

    Zero-initialised, so adding FiLM to a checkpoint trained without it starts as the identity.
    """

    def __init__(self, num_blocks: int, vision_dim: int, llm_dim: int):
        super().__init__()
        self.scale = nn.ModuleList(nn.Linear(llm_dim, vision_dim) for _ in range(num_blocks))
        self.shift = nn.ModuleList(nn.Linear(llm_dim, vision_dim) for _ in range(num_blocks))
        for layer in (*self.scale, *self.shift):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)


def _penultimate(
    tower: nn.Module, x: torch.Tensor, film: FiLM | None, language: torch.Tensor | None
) -> torch.Tensor:
    """Patch tokens (no class/register tokens) after the second-to-last block, before the final norm,
    as the official code reads them; with FiLM, each block's features are modulated between its
    attention and its MLP: x <- (1 + scale(l)) x + shift(l)."""
    last = len(tower.blocks) - 2
    if film is None:
        (feats,) = tower.forward_intermediates(
            x, indices=[last], norm=False, intermediates_only=True, output_fmt="NLC"
        )
        return feats
    x = tower.norm_pre(tower.patch_drop(tower._pos_embed(tower.patch_embed(x))))
    for i, blk in enumerate(tower.blocks[: last + 1]):
        x = x + blk.drop_path1(blk.ls1(blk.attn(blk.norm1(x))))
        x = x * (1 + film.scale[i](language).unsqueeze(1)) + film.shift[i](language).unsqueeze(1)
        x = x + blk.drop_path2(blk.ls2(blk.mlp(blk.norm2(x))))
    return x[:, tower.num_prefix_tokens :]


class FusedVisionBackbone(nn.Module):
    """Both towers read at the second-to-last block and concatenated channel-wise, per camera.

    Input: (B, 6 * n_cameras, H, W), each camera's DINOv2-normalised channels then SigLIP-normalised
    ones (the processor builds them). Output: (B, n_cameras * patches, dino_dim + siglip_dim).
    `film_dim` (the LLM width) adds FiLM from the mean language embedding to both towers.
    """

    def __init__(
        self,
        model_ids: list[str],
        image_size: int,
        overrides: list[dict[str, Any]],
        film_dim: int | None = None,
    ):
        super().__init__()
        # The attribute names are the official checkpoint's (vision_backbone.featurizer / fused_featurizer).
        self.featurizer = make_tower(model_ids[0], image_size, overrides[0])
        self.fused_featurizer = make_tower(model_ids[1], image_size, overrides[1])
        self.embed_dim = self.featurizer.embed_dim + self.fused_featurizer.embed_dim
        self.num_patches = self.featurizer.patch_embed.num_patches
        self.film = None
        if film_dim is not None:
            self.film = nn.ModuleDict(
                {
                    name: FiLM(len(tower.blocks) - 1, tower.embed_dim, film_dim)
                    for name, tower in (
                        ("featurizer", self.featurizer),
                        ("fused_featurizer", self.fused_featurizer),
                    )
                }
            )

    def forward(self, pixels: torch.Tensor, language: torch.Tensor | None = None) -> torch.Tensor:
        film = dict(self.film.items()) if self.film is not None else {}
        if self.film is not None and language is None:
            raise ValueError("FiLM needs the mean language embedding")
        per_camera = []
        for image in pixels.split(6, dim=1):
            dino, siglip = image.split(3, dim=1)
            feats = [
                _penultimate(self.featurizer, dino, film.get("featurizer"), language),
                _penultimate(self.fused_featurizer, siglip, film.get("fused_featurizer"), language),
            ]
            per_camera.append(torch.cat(feats, dim=2))
        return torch.cat(per_camera, dim=1)


class FusedProjector(nn.Module):
    """vision_dim -> 4 vision_dim -> llm_dim -> llm_dim with GELUs (the fused-backbone projector)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1, self.act_fn2 = nn.GELU(), nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))
