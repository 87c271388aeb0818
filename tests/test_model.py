"""WCM model behaviour: shapes, action-free value, identity start, SIGReg, masking, errors."""

from __future__ import annotations

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
from lerobot_wcm.critic.sigreg import SIGReg
from lerobot_wcm.data.returns import ReturnDefinition

TASKS = ["reach the red target", "reach the blue target"]
CAMS = ["observation.images.front", "observation.images.wrist"]


def make_critic(cameras=CAMS[:1], **kw) -> WCMRewardModel:
    torch.manual_seed(0)
    features = {c: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for c in cameras}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (4,))
    features["action"] = PolicyFeature(FeatureType.ACTION, (2,))
    rd = ReturnDefinition(c_fail=dict.fromkeys(TASKS, 10.0), raw_min=dict.fromkeys(TASKS, -20.0), raw_max=dict.fromkeys(TASKS, 0.0))
    defaults = dict(input_features=features, tasks=TASKS, text_encoder=None, return_definition=rd, device="cpu", dim_model=32, n_heads=2, cnn_channels=(8, 16), dim_feedforward=64, value_hidden_dim=32, action_hidden_dim=16, sigreg_num_directions=64)
    return WCMRewardModel(WCMConfig(**{**defaults, **kw})).eval()


def make_batch(critic: WCMRewardModel, b: int = 4, t: int | None = None, seed: int = 0) -> dict:
    """A training chunk (K-1 history frames, L targets, one successor) or, with t, t frames."""
    g = torch.Generator().manual_seed(seed)
    k = critic.config.n_obs_steps
    t = k + critic.config.chunk_size if t is None else t
    batch = {c: torch.rand(b, t, 3, 32, 32, generator=g) for c in critic.config.camera_keys}
    batch["observation.state"] = torch.randn(b, t, 4, generator=g)
    batch["action"] = torch.randn(b, max(t - 1, 1), 2, generator=g)
    batch["task"] = [TASKS[i % 2] for i in range(b)]
    batch["return"] = torch.rand(b, generator=g) * 2 - 1
    return batch


@pytest.mark.parametrize("cameras", [CAMS[:1], CAMS])
def test_shapes_and_loss_terms(cameras):
    critic = make_critic(cameras)
    batch = make_batch(critic)
    obs, tasks, valid = critic._prepare(batch)
    k, n_chunk, d = 3, critic.config.chunk_size, 32
    t, w = k + n_chunk, n_chunk + 1
    out = critic.model(obs, tasks, valid, batch["action"], returns=critic.window_returns(batch["return"], tasks, w))
    assert out.value.shape == (4, w) and out.h.shape == (4, w, d) and out.z.shape == (4, t, d)
    assert out.z_pred.shape == out.z_target.shape == (4, w - 1, d)
    assert torch.equal(out.z_target, out.z[:, k:])
    assert not out.z_target.requires_grad
    for term in (out.loss, out.loss_value, out.loss_pred, out.loss_sigreg):
        assert term.ndim == 0 and torch.isfinite(term)
    cfg = critic.config
    assert torch.allclose(out.loss, out.loss_value + cfg.lambda_pred * out.loss_pred + cfg.eta_sigreg * out.loss_sigreg)
    assert critic.compute_reward(batch).shape == (4,)


def test_value_does_not_depend_on_the_action():
    critic = make_critic()
    batch = make_batch(critic)
    action = batch["action"].clone().requires_grad_(True)
    obs, tasks, valid = critic._prepare(batch)
    out = critic.model(obs, tasks, valid, action)
    (grad,) = torch.autograd.grad(out.value.sum(), action, allow_unused=True)
    assert grad is None or torch.count_nonzero(grad) == 0
    other = critic.model(obs, tasks, valid, torch.randn_like(action)).value
    assert torch.equal(out.value, other)
    # Inference ignores actions, including a dataset item's single current-frame action.
    assert torch.equal(critic.compute_reward(batch), critic.compute_reward(dict(batch, action=batch["action"][:, 0])))


def test_world_head_starts_at_identity_and_then_uses_the_action():
    critic = make_critic()
    batch = make_batch(critic)
    obs, tasks, valid = critic._prepare(batch)
    out = critic.model(obs, tasks, valid, batch["action"])
    k = critic.config.n_obs_steps
    assert torch.allclose(out.z_pred, out.z[:, k - 1 : -1], atol=1e-6)
    # A few optimisation steps move it away from identity, through the action.
    critic.train()
    opt = torch.optim.SGD(critic.parameters(), lr=0.1)
    for _ in range(3):
        loss, _ = critic.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    critic.eval()
    a = torch.randn_like(batch["action"])
    z_pred_1 = critic.model(obs, tasks, valid, a).z_pred
    z_pred_2 = critic.model(obs, tasks, valid, a + 1.0).z_pred
    assert not torch.equal(z_pred_1, z_pred_2)


def test_sigreg_is_small_for_gaussians_and_large_for_collapse():
    torch.manual_seed(0)
    sigreg = SIGReg(num_directions=256)
    gaussian = sigreg(torch.randn(4, 256, 32))
    collapsed = sigreg(torch.randn(1, 1, 32).expand(4, 256, 32) + 0.01 * torch.randn(4, 256, 32))
    shrunk = sigreg(0.1 * torch.randn(4, 256, 32))
    # Under the null, N * integral of |ecf - cf|^2 is O(1) (about 1.06 for this weight and grid).
    assert gaussian < 1.5
    assert collapsed > 50 * gaussian and shrunk > 20 * gaussian
    # The mask drops samples: a padded garbage sample must not change the statistic.
    x = torch.randn(2, 64, 16)
    mask = torch.ones(2, 64, dtype=torch.bool)
    x_bad, mask_bad = torch.cat([x, torch.full((2, 1, 16), 50.0)], 1), torch.cat([mask, torch.zeros(2, 1, dtype=torch.bool)], 1)
    g1, g2 = (torch.Generator().manual_seed(1) for _ in range(2))
    assert torch.allclose(sigreg(x, mask, g1), sigreg(x_bad, mask_bad, g2), atol=1e-5)


def test_padding_at_episode_start_is_ignored():
    critic = make_critic()
    batch = make_batch(critic, b=2, t=3)
    # Episode start: only the last frame of the window exists.
    pad = torch.tensor([[True, True, False]] * 2)
    padded = dict(batch, **{f"{k}_is_pad": pad for k in ("observation.images.front", "observation.state")})
    noisy = dict(padded)
    noisy["observation.images.front"] = batch["observation.images.front"].clone()
    noisy["observation.images.front"][:, :2] = torch.rand(2, 2, 3, 32, 32)
    noisy["observation.state"] = batch["observation.state"].clone()
    noisy["observation.state"][:, :2] = 100.0
    assert torch.allclose(critic.compute_reward(padded), critic.compute_reward(noisy), atol=1e-6)
    assert not torch.allclose(critic.compute_reward(padded), critic.compute_reward(batch), atol=1e-4)


def test_window_returns_step_forward_on_the_raw_scale():
    from lerobot_wcm.data.returns import discounted_returns, episode_rewards

    rd = ReturnDefinition(gamma=0.5, c_fail=dict.fromkeys(TASKS, 10.0), raw_min=dict.fromkeys(TASKS, -20.0), raw_max=dict.fromkeys(TASKS, 0.0))
    critic = make_critic(return_definition=rd)
    # A failure of 6 steps: G_1 .. G_5 must follow from G_1 alone.
    g = discounted_returns(episode_rewards(6, success=False, c_fail=10.0), 0.5)
    norm_t = torch.tensor([rd.normalize(g[1:2], TASKS[0])[0]] * 2, dtype=torch.float32)
    windows = critic.window_returns(norm_t, TASKS[:1] * 2, n_windows=5)
    raw = rd.denormalize(windows.numpy(), TASKS[0])
    assert raw.shape == (2, 5)
    assert torch.allclose(torch.tensor(raw[0]), torch.tensor(g[1:6]), atol=1e-4)


def test_lambda_zero_and_single_frame_ablations():
    history = make_critic(lambda_pred=0.0)
    loss, logs = history.train().forward(make_batch(history))
    assert "loss_pred" not in logs and torch.isfinite(loss)
    single = make_critic(n_obs_steps=1, lambda_pred=0.0, chunk_size=1)
    batch = make_batch(single, t=1)
    assert single.config.observation_delta_indices == [0, 1] and single.config.action_delta_indices == [0]
    assert single.compute_reward(batch).shape == (4,)
    squeezed = {k: (v[:, 0] if torch.is_tensor(v) and v.dim() > 2 else v) for k, v in batch.items()}
    assert torch.allclose(single.compute_reward(batch), single.compute_reward(squeezed))


def test_frame_stack_baseline_trains_and_ignores_padding():
    critic = make_critic(trunk="frame_stack")
    loss, _ = critic.train().forward(make_batch(critic))
    loss.backward()
    assert critic.model.trunk[0].weight.grad.abs().sum() > 0
    critic.eval()
    batch = make_batch(critic, b=2, t=3)
    pad = torch.tensor([[True, False, False]] * 2)
    padded = dict(batch, **{f"{k}_is_pad": pad for k in ("observation.images.front", "observation.state")})
    noisy = dict(padded, **{"observation.state": batch["observation.state"].clone()})
    noisy["observation.state"][:, 0] = 50.0
    assert torch.allclose(critic.compute_reward(padded), critic.compute_reward(noisy))
    with pytest.raises(ValueError, match="trunk"):
        make_critic(trunk="lstm")


def test_sigreg_placement_is_configurable():
    for target in ("z", "h"):
        critic = make_critic(sigreg_on=target, lambda_pred=0.0)
        batch = make_batch(critic)
        obs, tasks, valid = critic._prepare(batch)
        w = valid.shape[1] - 2
        out = critic.model(obs, tasks, valid, returns=critic.window_returns(batch["return"], tasks, w), sigreg_seed=3)
        x, mask = (out.z, valid) if target == "z" else (out.h, valid[:, 2:])
        expected = critic.model.sigreg(x.transpose(0, 1), mask.T, torch.Generator().manual_seed(3))
        assert torch.allclose(out.loss_sigreg, expected)


def test_clip_text_encoder_conditions_on_the_instruction_and_caches_it(tiny_clip):
    critic = make_critic(text_encoder=str(tiny_clip), tasks=[])
    calls = []
    critic.model.language.text_model.register_forward_hook(lambda *a: calls.append(1))
    batch = make_batch(critic)
    same = dict(batch, task=[TASKS[0]] * 4)
    other = dict(batch, task=[TASKS[1]] * 4)
    v1, v2 = critic.compute_reward(same), critic.compute_reward(other)
    assert not torch.allclose(v1, v2)
    critic.compute_reward(same)
    assert len(calls) == 2  # one text-encoder call per new instruction, none for a cached one
    assert not any(p.requires_grad for p in critic.model.language.text_model.parameters())


def test_hf_vision_tower_frozen(tiny_vit):
    critic = make_critic(vision_encoder="hf", vision_pretrained_name=str(tiny_vit), freeze_vision_encoder=True)
    tower = critic.model.obs_encoder.encoder.backbone.tower
    critic.train()
    assert not tower.training
    trainable = {id(p) for p in critic.get_optim_params()}
    assert not any(id(p) in trainable for p in tower.parameters())
    loss, _ = critic.forward(make_batch(critic))
    loss.backward()
    assert all(p.grad is None for p in tower.parameters())
    assert critic.model.obs_encoder.encoder.proj.weight.grad is not None


def test_vit_encoder_from_scratch_trains():
    critic = make_critic(vision_encoder="vit", vit_patch_size=8).train()
    loss, _ = critic.forward(make_batch(critic))
    loss.backward()
    assert critic.model.obs_encoder.encoder.patch.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("mutate", "error", "match"),
    [
        (lambda b: b.pop("observation.images.front"), KeyError, "this critic reads"),
        (lambda b: b.update({"observation.state": torch.zeros(4, 2, 4)}), ValueError, "expected"),
        (lambda b: b.update({"action": torch.zeros(4, 2, 2)}), ValueError, "one action per frame"),
        (lambda b: b.pop("return"), KeyError, "label-returns"),
        (lambda b: b.update({"return": torch.full((4,), float("nan"))}), ValueError, "NaN"),
        (lambda b: b.update({"task": ["open the door"] * 4}), KeyError, "open the door"),
    ],
)
def test_bad_batches_raise_clear_errors(mutate, error, match):
    critic = make_critic().train()
    batch = make_batch(critic)
    mutate(batch)
    with pytest.raises(error, match=match):
        critic.forward(batch)


def test_unknown_task_at_inference_names_the_fix():
    critic = make_critic()
    batch = make_batch(critic)
    with pytest.raises(KeyError, match="not seen in training"):
        critic.compute_reward(dict(batch, task=["open the door"] * 4))


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="vision_pretrained_name"):
        WCMConfig(vision_encoder="hf", device="cpu")
    with pytest.raises(ValueError, match="n_obs_steps"):
        WCMConfig(n_obs_steps=0, device="cpu")
    with pytest.raises(ValueError, match="image_features"):
        make_critic(image_features=["observation.images.side"])
