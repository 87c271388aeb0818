"""`recap_act`: ACT with the RECAP advantage indicator as one more token of its transformer encoder.

The indicator has three states, each a learned embedding: negative, positive, and unconditional
(the dropped-out indicator, which trains the unconditional policy that guidance needs). Its token
joins ACT's 1-D tokens (latent, state) with a learned positional embedding of its own. ACT's
forward is left as it is: forward pre-hooks on its encoder and decoder prepend the token and its
positional embedding, so the weights keep ACT's names and only `indicator.*` is new. ACT's VAE
encoder (training only) does not see the indicator: its latent is zero at inference, so the
indicator has to condition the encoder-decoder path, which it does there.

- `forward(batch, reduction=...)`: the ACT loss (per sample with reduction="none", as weighted_act,
  so AWR weighting composes) on the dataset's indicator `batch[advantage_key]`, each replaced by
  the unconditional state with probability `indicator_dropout` (torch's global RNG, which
  lerobot-train seeds). As in recap_pi0/pi05 this holds in eval() too (lerobot-train's validation).
- `predict_action_chunk` / `select_action`: conditioned on positive whatever the batch holds; with
  `cfg_beta != 1`, a = a_uncond + cfg_beta * (a_pos - a_uncond) from one pass over a doubled batch.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from torch import Tensor, nn

from lerobot_wcm.rl.recap.configuration_recap_act import RecapACTConfig
from lerobot_wcm.rl.weighted.modeling_weighted import WeightedACTPolicy

# The indicator states, rows of IndicatorToken.embed.
NEGATIVE, POSITIVE, UNCONDITIONAL = 0, 1, 2


def training_states(positive: Tensor, dropout: float, generator: torch.Generator | None = None) -> Tensor:
    """Per-sample indicator states (B,) from the boolean labels: POSITIVE / NEGATIVE, each replaced
    by UNCONDITIONAL with probability `dropout` (drawn on the CPU, from `generator` or torch's RNG)."""
    labels = positive.reshape(-1).bool().cpu()
    states = torch.where(labels, POSITIVE, NEGATIVE)
    dropped = torch.rand(labels.shape, generator=generator) < dropout
    return torch.where(dropped, UNCONDITIONAL, states).to(positive.device)


def guided_actions(a_pos: Tensor, a_uncond: Tensor, beta: float) -> Tensor:
    """Classifier-free guidance on the action chunk: a_uncond + beta * (a_pos - a_uncond)."""
    return a_uncond + beta * (a_pos - a_uncond)


class IndicatorToken(nn.Module):
    """The indicator embedding, put into ACT's encoder input by hooks while `conditioned` is active."""

    def __init__(self, encoder: nn.Module, decoder: nn.Module, dim_model: int):
        super().__init__()
        self.embed = nn.Embedding(3, dim_model)
        self.pos_embed = nn.Embedding(1, dim_model)
        self._states: Tensor | None = None
        # Hooks, not submodules: the encoder and decoder stay where ACT keeps them (model.*).
        encoder.register_forward_pre_hook(self._encoder_input, with_kwargs=True)
        decoder.register_forward_pre_hook(self._decoder_input, with_kwargs=True)

    @contextmanager
    def conditioned(self, states: Tensor) -> Iterator[None]:
        """Within the block, ACT's encoder sees the indicator token of `states` (B,)."""
        self._states = states
        try:
            yield
        finally:
            self._states = None

    def _pos(self, like: Tensor) -> Tensor:
        return self.pos_embed.weight.unsqueeze(1).to(like.dtype)  # (1, 1, D), as ACT's (S, 1, D)

    def _check(self, kwargs: dict, key: str) -> None:
        if self._states is None:
            raise RuntimeError(
                "recap_act's ACT ran without an advantage indicator: call the policy's forward / "
                "predict_action_chunk / select_action, not policy.model directly."
            )
        if kwargs.get(key) is None:
            raise RuntimeError(
                f"ACT no longer passes {key}= to its encoder/decoder: lerobot_wcm/rl/recap/"
                "modeling_recap_act.py must be updated for this LeRobot version."
            )

    def _encoder_input(self, module: nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        self._check(kwargs, "pos_embed")
        (x, *rest) = args  # (S, B, D)
        if self._states.shape != (x.shape[1],):
            raise ValueError(f"{tuple(self._states.shape)} indicator states for a batch of {x.shape[1]}.")
        token = self.embed(self._states.to(x.device)).to(x.dtype).unsqueeze(0)  # (1, B, D)
        pos = kwargs["pos_embed"]
        return (torch.cat([token, x]), *rest), {**kwargs, "pos_embed": torch.cat([self._pos(pos), pos])}

    def _decoder_input(self, module: nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        # The decoder cross-attends to the encoder output, whose keys carry the same positions.
        self._check(kwargs, "encoder_pos_embed")
        pos = kwargs["encoder_pos_embed"]
        return args, {**kwargs, "encoder_pos_embed": torch.cat([self._pos(pos), pos])}


class RecapACTPolicy(WeightedACTPolicy):
    """ACT with RECAP advantage conditioning and classifier-free guidance."""

    config_class = RecapACTConfig
    name = "recap_act"

    def __init__(self, config: RecapACTConfig, **kwargs: Any):
        super().__init__(config, **kwargs)
        self.indicator = IndicatorToken(self.model.encoder, self.model.decoder, config.dim_model)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """ACT's loss on the dataset's indicator (dropped out with probability indicator_dropout)."""
        key = self.config.advantage_key
        if key not in batch:
            raise KeyError(
                f"The recap_act loss needs the boolean advantage column {key!r}, which this batch lacks: "
                "label the dataset with `lerobot-wcm label-advantages` and train on the labelled copy."
            )
        states = training_states(batch[key], self.config.indicator_dropout)
        if states.shape[0] != batch[ACTION].shape[0]:
            raise ValueError(f"{states.shape[0]} {key!r} values for a batch of {batch[ACTION].shape[0]}.")
        with self.indicator.conditioned(states):
            return super().forward(batch, reduction=reduction)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """The chunk conditioned on positive; with cfg_beta != 1, classifier-free guided.

        The no_grad is this method's own (no decorated stock method is called), so that
        `inspect.unwrap` gives a differentiable chunk, as the on-policy Gaussian adapter needs.
        """
        self.eval()
        beta = self.config.cfg_beta
        inputs = self._model_inputs(batch)
        bsize = (inputs[OBS_IMAGES][0] if OBS_IMAGES in inputs else inputs[OBS_ENV_STATE]).shape[0]
        if beta == 1.0:
            return self.conditioned_chunk(inputs, torch.full((bsize,), POSITIVE))
        # One pass over the doubled batch: positive rows first, unconditional rows after.
        doubled = {
            k: [torch.cat([v, v]) for v in vs] if k == OBS_IMAGES else torch.cat([vs, vs])
            for k, vs in inputs.items()
        }
        states = torch.cat([torch.full((bsize,), POSITIVE), torch.full((bsize,), UNCONDITIONAL)])
        a_pos, a_uncond = self.conditioned_chunk(doubled, states).chunk(2)
        return guided_actions(a_pos, a_uncond, beta)

    def conditioned_chunk(self, inputs: dict[str, Any], states: Tensor) -> Tensor:
        """ACT's chunk for model inputs (see `_model_inputs`) under the given indicator states."""
        with self.indicator.conditioned(states):
            return self.model(inputs)[0]

    def _model_inputs(self, batch: dict[str, Tensor]) -> dict[str, Any]:
        """What ACT reads at inference: its state inputs and the list of camera images."""
        inputs = {k: batch[k] for k in (OBS_STATE, OBS_ENV_STATE) if k in batch}
        if self.config.image_features:
            inputs[OBS_IMAGES] = [batch[key] for key in self.config.image_features]
        return inputs
