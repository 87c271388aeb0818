"""A streaming critic for control loops and vectorised envs.

Each step encodes only the new frame of every env and keeps a ring buffer of the last K
(language-conditioned) latents per env, so a step costs one frame encoding plus a K-token trunk
pass, instead of re-encoding K frames. Values equal the full recomputation on K-frame windows
(`tests/test_streaming.py`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from lerobot_wcm.critic.inputs import check_frames

if TYPE_CHECKING:
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel


class StreamingCritic:
    """V_t for `num_envs` environments stepped together.

    Usage::

        stream = StreamingCritic(critic, num_envs=16, preprocessor=pre)
        for obs, first in env_loop():          # obs: dict of [N, ...] tensors, first: [N] bool
            values = stream.step(obs, tasks, first=first)   # [N]

    `first[i]` marks the first frame of a new episode in env i (as after an auto-reset): its
    history is cleared before the frame is added. Frames are checked against the critic's
    `input_features` as in `compute_reward`; images may be uint8 (0..255) or float in [0, 1].
    """

    def __init__(
        self,
        critic: WCMRewardModel,
        num_envs: int = 1,
        preprocessor: PolicyProcessorPipeline | None = None,
        compile: bool = False,
    ):
        self.critic = critic.eval()
        self.model = critic.model
        self.preprocessor = preprocessor
        self.k = critic.config.n_obs_steps
        self.keys = critic.config.observation_keys
        device = next(critic.parameters()).device
        self.latents = torch.zeros(num_envs, self.k, critic.config.dim_model, device=device)
        self.valid = torch.zeros(num_envs, self.k, dtype=torch.bool, device=device)
        # Optional torch.compile of the frame encoder. On a 2-core CPU it measured 1.55x faster
        # at 16 envs and no faster for one env (`benchmarks/speed.py --compile`), after a
        # compilation of about a minute on the first step.
        self._encode = torch.compile(self.model.encode) if compile else self.model.encode

    @property
    def num_envs(self) -> int:
        return self.latents.shape[0]

    @torch.inference_mode()
    def reset(self, env_ids: Tensor | list[int] | None = None) -> None:
        """Forget the history of `env_ids` (all envs when None)."""
        if env_ids is None:
            self.valid.zero_()
        else:
            self.valid[torch.as_tensor(env_ids, device=self.valid.device, dtype=torch.long)] = False

    def _frame(self, key: str, x: Tensor) -> Tensor:
        """One frame per env [N, ...], checked and converted as every critic input is (uint8 -> [0, 1])."""
        # step encodes with model.encode directly, so it must run the checks `_prepare` runs.
        x = check_frames(self.critic.config, key, x)
        ndim = len(self.critic.config.input_features[key].shape)
        if x.dim() != ndim + 1:
            raise ValueError(f"{key} has shape {tuple(x.shape)}; step takes one frame per env, [N, <{ndim} feature dims>].")
        return x

    @torch.inference_mode()
    def step(self, obs: dict[str, Any], tasks: list[str] | str, first: Tensor | None = None) -> Tensor:
        """Add one frame per env and return the envs' values [N]."""
        if isinstance(tasks, str):
            tasks = [tasks] * self.num_envs
        if self.preprocessor is not None:
            obs = self.preprocessor({**obs, "task": tasks})
        missing = [k for k in self.keys if k not in obs]
        if missing:
            raise KeyError(f"Observation has no {missing}; the critic reads {self.keys}.")
        # Check every frame before touching the history, so a refused step leaves it as it was.
        frame = {k: self._frame(k, obs[k]).unsqueeze(1) for k in self.keys}  # [N, 1, ...]
        if next(iter(frame.values())).shape[0] != self.num_envs:
            raise ValueError(f"Expected {self.num_envs} envs, got {next(iter(frame.values())).shape[0]}.")
        if first is not None:
            self.reset(torch.as_tensor(first, device=self.valid.device).nonzero().flatten())
        _, x = self._encode(frame, tasks)
        self.latents = torch.roll(self.latents, shifts=-1, dims=1)
        self.valid = torch.roll(self.valid, shifts=-1, dims=1)
        self.latents[:, -1] = x[:, 0]
        self.valid[:, -1] = True
        h = self.model.trunk_windows(self.latents, self.valid)
        return self.model.value_head(h)[:, 0]
