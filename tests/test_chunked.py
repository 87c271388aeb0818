"""Chunked training computes exactly what the per-window critic computes, on the same weights,
for every trunk (`trunk_flags`: transformer, frame_stack, and hf_lm on a tiny Gemma-3)."""

from __future__ import annotations

import torch
from test_model import make_batch, make_critic

CAM, STATE = "observation.images.front", "observation.state"


def _chunk_with_boundaries(critic, b: int = 3):
    """A chunk whose first sample starts an episode (padded history) and whose second ends one."""
    batch = make_batch(critic, b=b)
    t = batch[CAM].shape[1]
    pad = torch.zeros(b, t, dtype=torch.bool)
    pad[0, :2] = True  # episode starts at frame 2
    pad[1, -3:] = True  # episode ends 3 frames before the chunk does
    batch[f"{CAM}_is_pad"] = batch[f"{STATE}_is_pad"] = pad
    batch["action_is_pad"] = pad[:, :-1].clone()
    return batch


def _window(batch: dict, start: int, length: int) -> dict:
    out = {}
    for key, v in batch.items():
        if torch.is_tensor(v) and v.dim() >= 2 and key != "return":
            out[key] = v[:, start : start + length]
        else:
            out[key] = v
    return out


def test_chunk_values_equal_per_window_values(trunk_flags):
    critic = make_critic(chunk_size=6, **trunk_flags)
    batch = _chunk_with_boundaries(critic)
    k = critic.config.n_obs_steps
    obs, tasks, valid = critic._prepare(batch)
    chunk = critic.model(obs, tasks, valid)
    n_windows = valid.shape[1] - k + 1
    assert chunk.value.shape == (3, n_windows)
    for w in range(n_windows):
        alone = critic.compute_reward(_window(batch, w, k))  # the K frames ending at frame k-1+w
        exists = valid[:, k - 1 + w]
        assert torch.allclose(chunk.value[exists, w], alone[exists], atol=1e-6), w


def test_chunk_losses_equal_the_mean_of_per_window_losses(trunk_flags):
    critic = make_critic(chunk_size=5, eta_sigreg=0.0, **trunk_flags)
    batch = _chunk_with_boundaries(critic)
    k = critic.config.n_obs_steps
    obs, tasks, valid = critic._prepare(batch)
    n_windows = valid.shape[1] - k + 1
    returns = critic.window_returns(batch["return"], tasks, n_windows)
    chunk = critic.model(obs, tasks, valid, batch["action"], ~batch["action_is_pad"], returns)

    value_err, pred_err = [], []
    for w in range(n_windows):
        exists = valid[:, k - 1 + w]
        alone = critic.compute_reward(_window(batch, w, k))
        value_err.append((alone - returns[:, w]).square()[exists])
        if w < n_windows - 1:
            # K+1 frames: the window and its successor, the per-window world-head sample.
            sub = _window(batch, w, k + 1)
            o, ts, v = critic._prepare(sub)
            single = critic.model(o, ts, v, sub["action"])
            has_target = exists & valid[:, k + w] & ~batch["action_is_pad"][:, k - 1 + w]
            pred_err.append((single.z_pred[:, 0] - single.z_target[:, 0]).square().mean(-1)[has_target])
    assert torch.allclose(chunk.loss_value, torch.cat(value_err).mean(), atol=1e-6)
    assert torch.allclose(chunk.loss_pred, torch.cat(pred_err).mean(), atol=1e-6)


def test_chunked_delta_indices():
    critic = make_critic(chunk_size=4)
    assert critic.config.observation_delta_indices == [-2, -1, 0, 1, 2, 3, 4]
    assert critic.config.action_delta_indices == [-2, -1, 0, 1, 2, 3]
