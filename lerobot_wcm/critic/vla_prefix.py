"""A VLA's own prefix as WCM's frame encoder: the π0 / π0.5 / SmolVLA policy's image and
language tokens through its VLM, one pooled latent per frame.

This is what the on-policy critic of RLinf reads for π0.5 (an MLP on the mean of the VLM prefix
output over the image and language tokens); WCM reads it over K frames. The policy is loaded
with LeRobot's own classes (`from_pretrained`) and run with its own preprocessing: its saved
`policy_preprocessor.json` (normalisation with the policy's stats, the prompt format, its
tokenizer; π0.5 writes the discretised state into the prompt), its image resize-with-pad, its
`embed_prefix` and its VLM. Nothing of the policy is copied here; this module only calls it.

SmolVLA's prefix also holds a state token (after the language, in an attention block of its own
that the image and language tokens do not attend to), optional special tokens around each
image, and padding to `prefix_length`: the pooling reads only the image and language tokens.

A frozen VLA (the default) is not a submodule of the critic: its weights are the policy's, so a
critic checkpoint records the VLA (path, revision, fingerprint) instead of holding a copy of a
2B-parameter model, and `cache-latents` can store its features once.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from lerobot_wcm.critic.fingerprint import tensors_fingerprint

POOLINGS = ("mean", "per_camera")
# The one latent token of mean pooling (per-camera pooling names its tokens by camera).
PREFIX_TOKEN = "vla_prefix"
POLICY_PREPROCESSOR_FILE = "policy_preprocessor.json"
SUPPORTED = (
    "π0 (pi0), π0.5 (pi05) and SmolVLA (smolvla) checkpoints, or policies built on them such as recap_pi0 / recap_pi05"
)


def load_vla(path: str, revision: str | None = None) -> Any:
    """The LeRobot policy at `path` (Hub id or folder), refused unless it is a π0 / π0.5 / SmolVLA."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    try:
        config = PreTrainedConfig.from_pretrained(path, revision=revision)
    except (FileNotFoundError, OSError) as e:
        raise FileNotFoundError(f"vla_path={path!r} is not a LeRobot policy checkpoint (folder or Hub id): {e}") from e
    if not isinstance(config, PI0Config | PI05Config | SmolVLAConfig):
        raise ValueError(
            f"vla_path={path!r} holds a {config.type!r} policy; the VLA-prefix encoder reads {SUPPORTED}."
        )
    return get_policy_class(config.type).from_pretrained(path, config=config, revision=revision)


def mean_pool(out: Tensor, valid: Tensor) -> Tensor:
    """The mean of the prefix output [N, S, D] over its valid tokens [N, S]: [N, D]."""
    weight = valid.to(out.dtype).unsqueeze(-1)
    return (out * weight).sum(1) / weight.sum(1).clamp(min=1.0)


class Prefix(NamedTuple):
    """What :func:`prefix_pass` returns."""

    out: Tensor  # [N, S, D] the VLM output
    valid: Tensor  # [N, S] the valid image and language tokens (what the critic pools)
    spans: list[tuple[int, int]]  # each image's image tokens, in the policy's camera order
    pad: Tensor  # [N, S] the prefix's padding mask, which its denoise_step reads (SmolVLA: + state)
    cache: Any  # the KV cache its denoise_step reads (with use_cache), else None


def vlm_hidden_size(policy: Any) -> int:
    """The width of a π0 / π0.5 / SmolVLA prefix output: its VLM's hidden size."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    smolvla = isinstance(policy.config, SmolVLAConfig)
    vlm = policy.model.vlm_with_expert if smolvla else policy.model.paligemma_with_expert.paligemma
    return int(vlm.config.text_config.hidden_size)


def prefix_pass(policy: Any, batch: dict[str, Tensor], use_cache: bool = False) -> Prefix:
    """The policy's own prefix pass (as its sample_actions runs it, which LeRobot 0.6.1 keeps inline
    under no_grad), on a batch its preprocessor made (:class:`Prefix`). The one place that knows each
    type's prefix layout; the critic's encoder and the on-policy adapters both call it."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

    model = policy.model
    device = next(policy.parameters()).device
    tokens = batch[OBS_LANGUAGE_TOKENS].to(device)
    masks = batch[OBS_LANGUAGE_ATTENTION_MASK].to(device)
    if isinstance(policy.config, SmolVLAConfig):
        # The policy's own state preparation (Aloha's): it works in place, on a copy here.
        batch = policy._prepare_batch({**batch, OBS_STATE: batch[OBS_STATE].clone()})  # noqa: SLF001
        images, img_masks = policy.prepare_images(batch)
        embs, pad, att = model.embed_prefix(images, img_masks, tokens, masks, state=policy.prepare_state(batch))
        # use_cache=True as in sample_actions: every layer self-attends over the prefix (without
        # the cache the cross-attention layers would want the expert's input).
        (out, _), past_key_values = model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        # Layout: per image [start tokens] image tokens [end tokens], the language, then the
        # state, the first token of a later attention block (att 1), then padding.
        lang_end = int(att[0].int().argmax())
        lang_start = lang_end - tokens.shape[1]
        special = model.add_image_special_tokens
        start = len(model.global_image_start_token) if special else 0
        end = len(model.image_end_token) if special else 0
        per_image = lang_start // len(images)
        spans = [(i * per_image + start, (i + 1) * per_image - end) for i in range(len(images))]
        valid = torch.zeros_like(pad)
        for a, b in [*spans, (lang_start, lang_end)]:
            valid[:, a:b] = pad[:, a:b]
        return Prefix(out, valid, spans, pad, past_key_values if use_cache else None)
    images, img_masks = policy._preprocess_images(batch)  # noqa: SLF001  the policy's own resize-with-pad
    embs, pad, att = model.embed_prefix(images, img_masks, tokens, masks)
    mask_4d = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    # As the policy's own prefix pass does (sample_actions): the 4D mask needs eager attention.
    model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # noqa: SLF001
    (out, _), past_key_values = model.paligemma_with_expert.forward(
        attention_mask=mask_4d,
        position_ids=torch.cumsum(pad, dim=1) - 1,
        past_key_values=None,
        inputs_embeds=[embs, None],
        use_cache=use_cache,
    )
    per_image = (embs.shape[1] - tokens.shape[1]) // len(images)  # images come first, then language
    spans = [(i * per_image, (i + 1) * per_image) for i in range(len(images))]
    return Prefix(out, pad, spans, pad, past_key_values)


class VLAPrefix(nn.Module):
    """Frames (raw observations [N, ...], images in [0, 1]) and their instructions -> the VLM
    prefix output pooled to [N, n_tokens, feature_dim]: one token (`mean`: over every valid image
    and language token) or one per camera (`per_camera`: the mean of that camera's image tokens)."""

    def __init__(self, path: str, revision: str | None, cameras: list[str], pooling: str, freeze: bool):
        super().__init__()
        from lerobot.processor import (
            AddBatchDimensionProcessorStep,
            DeviceProcessorStep,
            PolicyProcessorPipeline,
        )

        if pooling not in POOLINGS:
            raise ValueError(f"vla_pooling must be one of {POOLINGS}, got {pooling!r}")
        policy = load_vla(path, revision)
        unread = [c for c in cameras if c not in policy.config.image_features]
        if unread:
            raise ValueError(
                f"The VLA at {path!r} does not read cameras {unread}; it reads {list(policy.config.image_features)}. "
                "Pick the critic's cameras with --reward_model.image_features."
            )
        pre = PolicyProcessorPipeline.from_pretrained(path, config_filename=POLICY_PREPROCESSOR_FILE, revision=revision)
        # The critic batches frames itself and moves them to the policy's device in forward.
        pre.steps = [s for s in pre.steps if not isinstance(s, AddBatchDimensionProcessorStep | DeviceProcessorStep)]
        self.preprocessor = pre
        self.path, self.pooling, self.frozen = path, pooling, freeze
        # The policy's order of its cameras is the order of their image tokens in the prefix.
        order = [k for k in policy.config.image_features if k in cameras]
        self.cameras, self.token_of_camera = cameras, [order.index(c) for c in cameras]
        self.tokens = [PREFIX_TOKEN] if pooling == "mean" else list(cameras)
        from lerobot.policies.pi05.configuration_pi05 import PI05Config
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        self.smolvla = isinstance(policy.config, SmolVLAConfig)
        self.feature_dim = vlm_hidden_size(policy)
        # π0.5 writes the discretised state into its prompt and SmolVLA's prefix embeds it (its
        # embed_prefix needs it); π0's prefix has no state.
        self.reads_state = self.smolvla or isinstance(policy.config, PI05Config)
        if freeze:
            policy.requires_grad_(False).eval()
            object.__setattr__(self, "policy", policy)  # outside the module tree: not in the critic's state dict
        else:
            self.policy = policy

    def _apply(self, fn, recurse: bool = True):  # .to(), .cuda(), .float() reach the held policy too
        super()._apply(fn, recurse)
        if self.frozen:
            self.policy._apply(fn, recurse)
        self._fingerprint = None  # a dtype change changes the bytes that are hashed
        return self

    def train(self, mode: bool = True) -> VLAPrefix:
        super().train(mode)
        if self.frozen:
            self.policy.eval()
        return self

    def forward(self, frames: dict[str, Tensor], tasks: list[str]) -> Tensor:
        device = next(self.policy.parameters()).device
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            batch = self.preprocessor({**{k: v.to(device) for k, v in frames.items()}, "task": list(tasks)})
            out, valid, spans, _, _ = prefix_pass(self.policy, batch)
        out = out.float()
        if self.pooling == "mean":
            return mean_pool(out, valid).unsqueeze(1)
        return torch.stack([out[:, spans[i][0] : spans[i][1]].mean(1) for i in self.token_of_camera], dim=1)

    def fingerprint(self) -> str:
        """SHA-256 of everything that determines the features: the policy's weights, its
        preprocessing (steps, their settings and stats) and the pooling.

        A frozen prefix's fingerprint is computed once: creating a critic on a prefix cache checks
        it twice (the critic's recorded VLA, then the cache), and hashing a real π0.5 takes seconds.
        """
        if self.frozen and getattr(self, "_fingerprint", None) is not None:
            return self._fingerprint
        steps = [(type(s).__name__, s.get_config() if hasattr(s, "get_config") else None) for s in self.preprocessor.steps]
        tensors = {f"policy.{k}": v for k, v in self.policy.state_dict().items()}
        for i, step in enumerate(self.preprocessor.steps):
            if hasattr(step, "state_dict"):
                tensors |= {f"pre{i}.{k}": v for k, v in step.state_dict().items()}
        fingerprint = tensors_fingerprint(tensors, [steps, self.pooling, self.cameras, list(self.policy.config.image_features)])
        if self.frozen:
            self._fingerprint = fingerprint
        return fingerprint


class VLAPrefixEncoder(nn.Module):
    """A `VLAPrefix` and a learned projection of its features to dim_model.

    `project` alone is the path for features cached by `lerobot-wcm cache-latents --vla_path`.
    """

    def __init__(self, path: str, revision: str | None, cameras: list[str], pooling: str, freeze: bool, dim: int):
        super().__init__()
        self.backbone = VLAPrefix(path, revision, cameras, pooling, freeze)
        self.proj = nn.Linear(self.backbone.feature_dim, dim)

    @property
    def feature_dim(self) -> int:
        return self.backbone.feature_dim

    def project(self, features: Tensor) -> Tensor:
        if features.shape[-1] != self.feature_dim:
            raise ValueError(
                f"Cached latents have {features.shape[-1]} features; this critic's VLA prefix gives "
                f"{self.feature_dim}. Re-run `lerobot-wcm cache-latents` with the critic's vla_path."
            )
        return self.proj(features)

    def forward(self, frames: dict[str, Tensor], tasks: list[str]) -> Tensor:
        return self.project(self.backbone(frames, tasks))
