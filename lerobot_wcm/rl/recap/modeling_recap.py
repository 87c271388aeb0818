"""RECAP policies: π0.5 and π0 with verified base-model loading and classifier-free guidance.

Training is the stock flow-matching loss (also per sample, `forward(batch, reduction="none")`), on
the training prompts, which carry the dataset's advantage indicator (see processor_recap). Sampling
(`select_action`, `predict_action_chunk`) uses the prompt that says "Advantage: positive"; with
`cfg_beta != 1` every denoising step runs the conditional and the unconditional prompt as one
doubled batch and combines v = v_u + β (v_c − v_u). Which prompt is used is decided by the method,
not by train()/eval() or by what the batch holds: lerobot-train computes its validation loss in
eval(), and offline evaluation samples from dataset batches that carry an action.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import torch
from huggingface_hub import hf_hub_download
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from huggingface_hub.errors import EntryNotFoundError
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.modeling_pi0 import PI0Policy
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from safetensors.torch import load_file
from torch import Tensor, nn

from lerobot_wcm.rl.recap.configuration_recap import RecapPI0Config, RecapPI05Config
from lerobot_wcm.rl.recap.processor_recap import (
    TRAINING_ATTENTION_MASK,
    TRAINING_TOKENS,
    UNCONDITIONAL_ATTENTION_MASK,
    UNCONDITIONAL_TOKENS,
)

logger = logging.getLogger(__name__)
P = TypeVar("P", bound="RecapPolicyMixin")


def guided_velocity(v_cond: Tensor, v_uncond: Tensor, beta: float) -> Tensor:
    """Classifier-free guidance for flow matching: v_uncond + beta * (v_cond - v_uncond)."""
    return v_uncond + beta * (v_cond - v_uncond)


@contextmanager
def guided_denoising(model: nn.Module, beta: float) -> Iterator[None]:
    """Within the block, `model.denoise_step` sees a doubled prefix (conditional rows, then
    unconditional rows) and returns the guided velocity for the original batch.

    The stock `sample_actions` calls `self.denoise_step(..., x_t=, timestep=)` once per Euler step
    with prefix tensors (KV cache, masks, π0's state) built from the batch it was given, so only
    x_t and the timestep need doubling; the override is an instance attribute, removed on exit.
    """
    stock: Callable[..., Tensor] = model.denoise_step

    def denoise_step(*, x_t: Tensor, timestep: Tensor, **prefix: Any) -> Tensor:
        both = stock(x_t=torch.cat([x_t, x_t]), timestep=torch.cat([timestep, timestep]), **prefix)
        v_cond, v_uncond = both.chunk(2)
        return guided_velocity(v_cond, v_uncond, beta)

    model.denoise_step = denoise_step
    try:
        yield
    finally:
        del model.denoise_step


def resolve_weights_file(name_or_path: str | Path, revision: str | None = None) -> Path:
    """model.safetensors of a local folder or a Hub repo; a clear error if there is none."""
    path = Path(name_or_path)
    if path.is_dir():
        if not (path / SAFETENSORS_SINGLE_FILE).is_file():
            raise FileNotFoundError(
                f"{path} has no {SAFETENSORS_SINGLE_FILE} (only safetensors weights are loaded)."
            )
        return path / SAFETENSORS_SINGLE_FILE
    try:
        return Path(hf_hub_download(str(name_or_path), SAFETENSORS_SINGLE_FILE, revision=revision))
    except (OSError, ValueError, EntryNotFoundError) as e:
        raise FileNotFoundError(
            f"Could not get {SAFETENSORS_SINGLE_FILE} from {str(name_or_path)!r}: it is neither a local "
            f"folder nor a reachable Hub repo ({type(e).__name__}: {e})."
        ) from e


class RecapPolicyMixin:
    """What RecapPI05Policy and RecapPI0Policy add to the stock policies (placed before them in the MRO)."""

    config: RecapPI05Config | RecapPI0Config
    model: nn.Module

    def __init__(
        self, config: RecapPI05Config | RecapPI0Config, *, load_base_model: bool = True, **kwargs: Any
    ):
        super().__init__(config, **kwargs)
        if load_base_model and config.base_model:
            self.load_verified_weights(config.base_model)

    @classmethod
    def from_pretrained(
        cls: type[P],
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        revision: str | None = None,
        **kwargs: Any,
    ) -> P:
        """Load a saved RECAP policy, failing loudly where the stock π loaders return random weights.

        Other keyword arguments of the stock loader (make_policy passes dataset_stats and
        dataset_meta) are accepted and not needed.
        """
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, revision=revision)
        if not isinstance(config, cls.config_class):
            raise TypeError(
                f"{pretrained_name_or_path} holds a {type(config).__name__}, "
                f"not a {cls.config_class.__name__}."
            )
        # The checkpoint holds every weight, so config.base_model is not loaded first.
        policy = cls(config, load_base_model=False)
        policy.load_verified_weights(pretrained_name_or_path, revision=revision)
        policy.to(config.device)
        policy.eval()
        return policy

    def load_verified_weights(self, name_or_path: str | Path, revision: str | None = None) -> None:
        """Load a π checkpoint through the stock key fixes; raise unless every weight fits."""
        state = load_file(resolve_weights_file(name_or_path, revision))
        # As the stock from_pretrained: openpi key renames, then the policy's "model." prefix.
        state = self._fix_pytorch_state_dict_keys(state, self.config)
        state = {k if k.startswith("model.") else f"model.{k}": v for k, v in state.items()}
        try:
            missing, unexpected = self.load_state_dict(state, strict=False)
        except RuntimeError as e:  # shape mismatches: another variant or size
            raise ValueError(f"The weights in {name_or_path} do not fit this {self.name} model: {e}") from e
        # A weight tied to a loaded one (safetensors keeps one copy of shared tensors) is loaded too.
        own = self.state_dict()
        loaded = {own[k].data_ptr() for k in state if k in own}
        missing = [k for k in missing if own[k].data_ptr() not in loaded]
        if missing or unexpected:
            raise ValueError(
                f"The weights in {name_or_path} do not match this {self.name} model: {len(missing)} missing "
                f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]}). Check that it "
                "is a checkpoint of the same policy and variant (paligemma_variant, action_expert_variant)."
            )
        logger.info("Loaded and verified %d weight tensors from %s", len(state), name_or_path)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """The stock flow-matching loss on the training prompts (the dataset's indicator, or none)."""
        missing = [k for k in (TRAINING_TOKENS, TRAINING_ATTENTION_MASK) if k not in batch]
        if missing:
            raise KeyError(
                f"The RECAP loss needs the training prompt {missing}, which the RECAP preprocessor adds "
                f"only to batches with the boolean column {self.config.advantage_key!r}: label the dataset "
                "with `lerobot-wcm label-advantages` and train on the labelled copy."
            )
        training = {
            **batch,
            OBS_LANGUAGE_TOKENS: batch[TRAINING_TOKENS],
            OBS_LANGUAGE_ATTENTION_MASK: batch[TRAINING_ATTENTION_MASK],
        }
        return super().forward(training, reduction=reduction)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Actions conditioned on positive; with cfg_beta != 1, classifier-free guided."""
        beta = self.config.cfg_beta
        if beta == 1.0:
            return super().predict_action_chunk(batch, **kwargs)
        return self.guided_action_chunk(batch, beta, **kwargs)

    def guided_action_chunk(self, batch: dict[str, Tensor], beta: float, **kwargs: Any) -> Tensor:
        """One sampling run over a doubled batch: conditional rows first, unconditional rows after."""
        missing = [k for k in (UNCONDITIONAL_TOKENS, UNCONDITIONAL_ATTENTION_MASK) if k not in batch]
        if missing:
            raise KeyError(
                f"cfg_beta={beta} needs the unconditional prompt {missing}, which the RECAP preprocessor "
                "(make_recap_pi05/pi0_pre_post_processors) adds at inference: run the observation through "
                "it, or set cfg_beta=1."
            )
        tokens = batch[OBS_LANGUAGE_TOKENS]
        bsize = tokens.shape[0]
        doubled = {
            k: torch.cat([v, v]) if isinstance(v, Tensor) and v.ndim and v.shape[0] == bsize else v
            for k, v in batch.items()
        }
        doubled[OBS_LANGUAGE_TOKENS] = torch.cat([tokens, batch[UNCONDITIONAL_TOKENS]])
        doubled[OBS_LANGUAGE_ATTENTION_MASK] = torch.cat(
            [batch[OBS_LANGUAGE_ATTENTION_MASK], batch[UNCONDITIONAL_ATTENTION_MASK]]
        )
        # The noise is drawn for the original batch, so that x_t (and the result) stay bsize rows.
        if kwargs.get("noise") is None:
            shape = (bsize, self.config.chunk_size, self.config.max_action_dim)
            kwargs["noise"] = self.model.sample_noise(shape, tokens.device)
        with guided_denoising(self.model, beta):
            return super().predict_action_chunk(doubled, **kwargs)


class RecapPI05Policy(RecapPolicyMixin, PI05Policy):
    """π0.5 with RECAP advantage conditioning."""

    config_class = RecapPI05Config
    name = "recap_pi05"


class RecapPI0Policy(RecapPolicyMixin, PI0Policy):
    """π0 with RECAP advantage conditioning."""

    config_class = RecapPI0Config
    name = "recap_pi0"
