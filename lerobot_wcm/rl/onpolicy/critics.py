"""The PPO trainer's critics, `--critic.type=wcm|mlp`, on the policy's detached per-decision features.

One decision is one executed action chunk; its features are what the policy adapter gives for it
(:meth:`lerobot_wcm.rl.onpolicy.policies.PolicyAdapter.features`, e.g. π0.5's VLM prefix mean, [B, F]).

- :class:`MLPCritic` (``mlp``): RLinf's single-frame value MLP (``rlinf/models/embodiment/modules/
  value_head.py``: hidden sizes (512, 128), GELU, no bias on the last layer), once per decision on its
  features alone. It is the critic the history critic reduces to with K = 1 and no prediction.
- :class:`WCMCritic` (``wcm``): the offline World Critic Model itself
  (:class:`lerobot_wcm.critic.modeling_wcm.WorldCriticModel`, unchanged) over the features of the last
  K decisions: each decision's features enter through WCM's state path (the ``observation.state``
  input: a learned projection added as the frame latent z; there is no camera), a learned task
  embedding is the one "instruction", the causal trunk gives h, the value head V(h) and the world head
  predicts the next decision's latent from h and the executed chunk (flattened), ẑ_{t+1} = z_t + Δ(h_t, a_t).
  No SIGReg (``eta_sigreg = 0``), as in the paper's on-policy runs.

Both critics share one interface:

- ``values(features [B, T, F], valid [B, T], first [B, T] | None) -> V [B, W]``, W = T − K + 1: V of the
  causal K-window ending at each decision K−1..T−1. ``valid`` is False on padding; ``first`` marks the
  first decision of an episode (after an autoreset), so a window never reads decisions of an earlier
  episode, even inside one rollout row. Padding and earlier episodes are masked as WCM's trunk masks
  padding, so their features never change V (they may even be NaN).
- ``loss(features, valid, returns [B, W], old_values [B, W], actions [B, T−1, chunk·A] | None, first)``:
  :func:`lerobot_wcm.rl.onpolicy.ppo.value_loss` (Huber + value clip) over the valid windows, plus, for
  ``wcm``, ``lambda_pred ×`` the prediction MSE against the detached next latent, masked where the next
  decision is padding or starts another episode. Returns ``(loss, stats)``.
- :class:`StreamingFeatureCritic` for rollouts: ``step(features [N, F], first [N]) -> V [N]`` with one
  history per env. For ``wcm`` it is :class:`lerobot_wcm.critic.streaming.StreamingCritic` (its ring
  buffer of the last K latents per env, reset where ``first``); its values equal ``values`` on the full
  windows (``tests/test_onpolicy_critics.py``).

V never reads the actions: they only reach the world head.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from lerobot_wcm.rl.onpolicy import ppo

CRITIC_TYPES = ("wcm", "mlp")
# WCM's input the features are fed through: its state path (a learned projection into z). The
# name is internal to this critic; nothing here is a robot state.
FEATURE_KEY = "observation.state"
# The one task of the learned task embedding (a constant learned bias on every latent).
TASK = "onpolicy"


def _check_features(features: Tensor, feature_dim: int, valid: Tensor | None, what: str = "features") -> None:
    if features.shape[-1] != feature_dim:
        raise ValueError(
            f"{what} have width {features.shape[-1]}, but this critic reads {feature_dim}: a critic whose "
            "features do not match the policy's. Build the critic with feature_dim equal to the width of "
            "the policy adapter's features (PolicyAdapter.features)."
        )
    finite = torch.isfinite(features).all(-1)
    if valid is not None:
        finite = finite | ~valid
    if not bool(finite.all()):
        raise ValueError(
            f"{what} hold NaN or inf values at valid decisions; the policy's features are broken."
        )


def _window_valid(valid: Tensor, first: Tensor | None, k: int) -> Tensor:
    """[B, W, K] bool: frame i of the window ending at decision K−1+w exists and is in that
    decision's episode (no episode start after it, up to the window's last decision)."""
    vw = valid.unfold(1, k, 1)  # [B, W, K]
    if first is None:
        return vw
    episode = first.long().cumsum(1).unfold(1, k, 1)  # episode index of each frame
    return vw & (episode == episode[..., -1:])


@dataclass
class CriticOutput:
    """One pass over T decisions, W = T − K + 1 windows."""

    values: Tensor  # [B, W]
    value_valid: Tensor  # [B, W] the windows whose last decision exists
    z_pred: Tensor | None = None  # [B, W−1, D] predicted next latents (wcm, with actions)
    z_target: Tensor | None = None  # [B, W−1, D] next decisions' latents, detached
    pred_valid: Tensor | None = None  # [B, W−1]


class OnPolicyCritic(nn.Module):
    """What both critics share: input checks, the PPO value loss and the streaming object."""

    kind: str
    history: int  # K, decisions per window
    feature_dim: int
    action_dim: int | None  # chunk·A, the flattened executed chunk the world head reads (wcm)
    lambda_pred: float = 0.0

    def _inputs(
        self, features: Tensor, valid: Tensor | None, first: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        if features.dim() != 3:
            raise ValueError(
                f"features must be [B, T, F] (decisions oldest first), got {tuple(features.shape)}"
            )
        b, t, _ = features.shape
        if t < self.history:
            raise ValueError(
                f"features have {t} decisions; a window needs K={self.history} (pad the history)."
            )
        if valid is None:
            valid = torch.ones(b, t, dtype=torch.bool, device=features.device)
        for name, mask in (("valid", valid), ("first", first)):
            if mask is not None and tuple(mask.shape) != (b, t):
                raise ValueError(
                    f"{name} has shape {tuple(mask.shape)}, expected {(b, t)} (one flag per decision)"
                )
        valid = valid.bool()
        _check_features(features, self.feature_dim, valid)
        # Padding never reaches the model: a NaN behind a zero attention weight would still be NaN.
        features = torch.where(
            valid[..., None], features, torch.zeros((), dtype=features.dtype, device=features.device)
        )
        return features.float(), valid, None if first is None else first.bool()

    def run(
        self,
        features: Tensor,
        valid: Tensor | None = None,
        first: Tensor | None = None,
        actions: Tensor | None = None,
    ) -> CriticOutput:
        raise NotImplementedError

    def values(self, features: Tensor, valid: Tensor | None = None, first: Tensor | None = None) -> Tensor:
        """V [B, W] of the K-window ending at each decision K−1..T−1 (see the module docstring)."""
        return self.run(features, valid, first).values

    def forward(self, features: Tensor, valid: Tensor | None = None, first: Tensor | None = None) -> Tensor:
        return self.values(features, valid, first)

    def loss(
        self,
        features: Tensor,
        valid: Tensor | None,
        returns: Tensor,
        old_values: Tensor,
        actions: Tensor | None = None,
        first: Tensor | None = None,
        value_clip: float | None = 0.2,
        huber_delta: float = 10.0,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """PPO's clipped Huber value loss over the valid windows, plus lambda_pred × the prediction
        MSE (wcm). Stats: ``value_loss``, ``value_clip_fraction``, ``pred_loss`` (wcm), ``critic_loss``."""
        out = self.run(features, valid, first, actions if self.lambda_pred > 0 else None)
        for name, x in (("returns", returns), ("old_values", old_values)):
            if tuple(x.shape) != tuple(out.values.shape):
                raise ValueError(
                    f"{name} has shape {tuple(x.shape)}, expected {tuple(out.values.shape)}: one per "
                    f"window, i.e. for decisions K-1..T-1 (K={self.history})"
                )
        loss, stats = ppo.value_loss(
            out.values, old_values, returns, clip=value_clip, huber_delta=huber_delta, mask=out.value_valid
        )
        if self.lambda_pred > 0 and out.z_pred is not None:
            err = (out.z_pred - out.z_target).square().mean(-1)
            mask = out.pred_valid.to(err.dtype)
            pred = (err * mask).sum() / mask.sum().clamp(min=1.0)
            loss = loss + self.lambda_pred * pred
            stats["pred_loss"] = pred.detach()
        stats["critic_loss"] = loss.detach()
        return loss, stats

    def streaming(self, num_envs: int) -> StreamingFeatureCritic:
        return StreamingFeatureCritic(self, num_envs)


class MLPCritic(OnPolicyCritic):
    """RLinf's single-frame value MLP on one decision's features (K = 1, no prediction)."""

    kind = "mlp"
    history = 1

    def __init__(self, feature_dim: int, hidden_sizes: tuple[int, ...] = (512, 128)):
        super().__init__()
        if feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {feature_dim}")
        self.feature_dim = int(feature_dim)
        self.action_dim = None
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        layers: list[nn.Module] = []
        width = self.feature_dim
        for h in self.hidden_sizes:
            layers += [nn.Linear(width, h), nn.GELU()]
            width = h
        layers.append(nn.Linear(width, 1, bias=False))
        self.mlp = nn.Sequential(*layers)

    def run(
        self,
        features: Tensor,
        valid: Tensor | None = None,
        first: Tensor | None = None,
        actions: Tensor | None = None,
    ) -> CriticOutput:
        features, valid, _ = self._inputs(features, valid, first)
        return CriticOutput(values=self.mlp(features).squeeze(-1), value_valid=valid)


class WCMCritic(OnPolicyCritic):
    """The World Critic Model over the features of the last K decisions (see the module docstring).

    ``self.model`` is a :class:`WorldCriticModel` and ``self.config`` its :class:`WCMConfig`, so that
    :class:`lerobot_wcm.critic.streaming.StreamingCritic` runs on this critic unchanged.
    """

    kind = "wcm"

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        history: int = 3,
        dim: int = 128,
        n_heads: int = 4,
        n_layers: int = 2,
        dim_feedforward: int | None = None,
        value_hidden_dim: int = 256,
        action_hidden_dim: int = 128,
        world_n_blocks: int = 2,
        lambda_pred: float = 0.4,
    ):
        super().__init__()
        from lerobot.configs import FeatureType, PolicyFeature

        from lerobot_wcm.critic.configuration_wcm import WCMConfig
        from lerobot_wcm.critic.modeling_wcm import WorldCriticModel

        if history < 1:
            raise ValueError(f"history (K, decisions the critic reads) must be >= 1, got {history}")
        if feature_dim < 1 or action_dim < 1:
            raise ValueError(f"feature_dim and action_dim must be >= 1, got {feature_dim} and {action_dim}")
        self.feature_dim, self.action_dim, self.history = int(feature_dim), int(action_dim), int(history)
        self.config = WCMConfig(
            input_features={
                FEATURE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(self.feature_dim,)),
                "action": PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,)),
            },
            text_encoder=None,
            tasks=[TASK],
            use_state=True,
            n_obs_steps=self.history,
            chunk_size=1,
            dim_model=dim,
            n_heads=n_heads,
            n_layers=n_layers,
            dim_feedforward=dim_feedforward or 4 * dim,
            value_hidden_dim=value_hidden_dim,
            value_head="mse",
            action_hidden_dim=action_hidden_dim,
            world_n_blocks=world_n_blocks,
            lambda_pred=lambda_pred,
            eta_sigreg=0.0,
            device="cpu",
            push_to_hub=False,
        )
        self.lambda_pred = float(lambda_pred)
        self.model = WorldCriticModel(self.config)

    def _encode(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """(z, language-conditioned latents), [B, T, D] each, decision by decision."""
        return self.model.encode({FEATURE_KEY: features}, [TASK] * features.shape[0])

    def _actions(self, actions: Tensor, b: int, t: int) -> Tensor:
        if actions.dim() == 4:  # [B, T-1, chunk, A]
            actions = actions.flatten(2)
        if actions.dim() != 3 or actions.shape[0] != b or actions.shape[1] < t - 1:
            raise ValueError(
                f"actions have shape {tuple(actions.shape)}; expected [B={b}, T-1={t - 1}, chunk*A] "
                "(the chunk executed at each decision but the last)."
            )
        if actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"actions have width {actions.shape[-1]}, but this critic's world head reads "
                f"{self.action_dim} (the executed chunk, flattened: executed steps x env action dims)."
            )
        if not bool(torch.isfinite(actions).all()):
            raise ValueError("actions hold NaN or inf values.")
        return actions.float()

    def run(
        self,
        features: Tensor,
        valid: Tensor | None = None,
        first: Tensor | None = None,
        actions: Tensor | None = None,
    ) -> CriticOutput:
        features, valid, first = self._inputs(features, valid, first)
        b, t, _ = features.shape
        k = self.history
        z, x = self._encode(features)
        d = x.shape[-1]
        w = t - k + 1
        xw = x.unfold(1, k, 1).permute(0, 1, 3, 2).reshape(b * w, k, d)  # [B*W, K, D]
        vw = _window_valid(valid, first, k).reshape(b * w, k)
        # Each window on its own (T = K): its own mask holds padding and earlier episodes out.
        h = self.model.trunk_windows(xw, vw).view(b, w, d)
        out = CriticOutput(values=self.model.value_head(h), value_valid=valid[:, k - 1 :])
        if actions is not None and w > 1:
            a = self._actions(actions, b, t)
            last = slice(k - 1, t - 1)  # windows that have a next decision in the batch
            out.z_pred = self.model.world_head(z[:, last], h[:, :-1], a[:, last])
            out.z_target = z[:, k:].detach()
            same_episode = torch.ones_like(valid[:, k:]) if first is None else ~first[:, k:]
            out.pred_valid = valid[:, last] & valid[:, k:] & same_episode
        return out


def make_critic(kind: str, feature_dim: int, action_dim: int | None = None, **kwargs: Any) -> OnPolicyCritic:
    """``--critic.type``: ``mlp`` (kwargs: hidden_sizes) or ``wcm`` (kwargs: WCMCritic's)."""
    if kind == "mlp":
        return MLPCritic(feature_dim, **kwargs)
    if kind == "wcm":
        if action_dim is None:
            raise ValueError(
                "The wcm critic's world head needs action_dim (executed chunk steps x env action dims)."
            )
        return WCMCritic(feature_dim, action_dim, **kwargs)
    raise ValueError(f"critic type must be one of {CRITIC_TYPES}, got {kind!r}")


class StreamingFeatureCritic:
    """V for `num_envs` envs stepped together, one decision per step::

        stream = StreamingFeatureCritic(critic, num_envs)
        values = stream.step(sample.features, first)   # [N]; first[i]: env i starts an episode

    ``first[i]`` clears env i's history before its decision is added (an autoreset). For ``wcm`` this
    is :class:`lerobot_wcm.critic.streaming.StreamingCritic`'s ring buffer of the last K latents; ``mlp``
    keeps no history. Values equal :meth:`OnPolicyCritic.values` on the same windows.
    """

    def __init__(self, critic: OnPolicyCritic, num_envs: int):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.critic = critic
        self.num_envs = int(num_envs)
        self._stream = None
        if isinstance(critic, WCMCritic):
            from lerobot_wcm.critic.streaming import StreamingCritic

            training = critic.training
            self._stream = StreamingCritic(critic, num_envs=self.num_envs)  # it puts the critic in eval mode
            critic.train(training)

    def reset(self, env_ids: Tensor | list[int] | None = None) -> None:
        """Forget the history of `env_ids` (all envs when None)."""
        if self._stream is not None:
            self._stream.reset(env_ids)

    @torch.inference_mode()
    def step(self, features: Tensor, first: Tensor | None = None) -> Tensor:
        if features.dim() != 2 or features.shape[0] != self.num_envs:
            raise ValueError(
                f"features must be [N={self.num_envs}, F], one decision per env; got {tuple(features.shape)}"
            )
        if first is not None and tuple(first.shape) != (self.num_envs,):
            raise ValueError(f"first must be [N={self.num_envs}] bool, got {tuple(first.shape)}")
        _check_features(features, self.critic.feature_dim, None)
        if self._stream is None:
            return self.critic.values(features[:, None])[:, 0]
        return self._stream.step(
            {FEATURE_KEY: features.float()}, TASK, first=None if first is None else first.bool()
        )
