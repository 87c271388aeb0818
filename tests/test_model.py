"""WCM model behaviour: shapes, action-free value, identity start, SIGReg, masking, errors."""

from __future__ import annotations

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
from lerobot_wcm.critic.sigreg import SIGReg
from lerobot_wcm.critic.streaming import StreamingCritic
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


def fit(critic: WCMRewardModel, batch: dict, opt: torch.optim.Optimizer, steps: int) -> None:
    """`steps` optimiser steps of the critic's own training loss on one batch; leaves it in eval mode."""
    critic.train()
    for _ in range(steps):
        loss, _ = critic.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    critic.eval()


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
    fit(critic, batch, torch.optim.SGD(critic.parameters(), lr=0.1), steps=3)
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
    # Every other path reuses the cache too: a training step and a streaming step.
    critic.train().forward(same)[0].backward()
    StreamingCritic(critic, num_envs=4).step({key: same[key][:, -1] for key in critic.config.observation_keys}, TASKS[1])
    assert len(calls) == 2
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


# ---- SIGReg against an independent Epps–Pulley integral -----------------------------------------
def _epps_pulley(x: torch.Tensor, directions: torch.Tensor, n_points: int, t_max: float = 3.0) -> float:
    """N ∫_{-t_max}^{t_max} |φ̂(t) − e^{−t²/2}|² e^{−t²/2} dt, trapezoid on n_points knots, mean over directions.

    Written from the definition (the full line integral, float64, one direction at a time), not
    from SIGReg's half-line weights.
    """
    t = torch.linspace(-t_max, t_max, n_points, dtype=torch.float64)
    cf = torch.exp(-t.square() / 2)
    proj = x.double() @ directions.double()  # [N, M]
    per_direction = []
    for m in range(proj.shape[1]):
        arg = proj[:, m, None] * t  # [N, knots]
        ecf_re, ecf_im = arg.cos().mean(0), arg.sin().mean(0)
        per_direction.append(torch.trapezoid(((ecf_re - cf).square() + ecf_im.square()) * cf, t))
    return len(x) * torch.stack(per_direction).mean().item()


def _sigreg_directions(dim: int, num_directions: int, seed: int) -> torch.Tensor:
    # SIGReg takes no directions argument: draw them as it does, from a generator seeded alike.
    d = torch.randn(dim, num_directions, generator=torch.Generator().manual_seed(seed))
    return d / d.norm(dim=0, keepdim=True)


@pytest.mark.parametrize("kind", ["gaussian", "shrunk", "collapsed", "shifted"])
def test_sigreg_equals_an_independent_epps_pulley_integral(kind):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(256, 32, generator=g)
    x = {"gaussian": x, "shrunk": 0.1 * x, "collapsed": x[:1].expand(256, 32) + 0.01 * x, "shifted": x + 1.0}[kind]
    sigreg = SIGReg(num_directions=64)  # 17 knots on [0, 3]
    got = sigreg(x, generator=torch.Generator().manual_seed(7)).item()
    directions = _sigreg_directions(32, 64, seed=7)
    # Same knots (17 on [0, 3] are 33 on [-3, 3]): only float32 vs float64 differs (measured about 1e-7).
    assert got == pytest.approx(_epps_pulley(x, directions, 33), rel=1e-5)
    # The true integral (6001 knots): 17 knots' quadrature error, measured 2e-6 .. 4.5e-4 relative
    # over these inputs (largest for shrunk), hence 1e-3.
    assert got == pytest.approx(_epps_pulley(x, directions, 6001), rel=1e-3)


def test_sigreg_with_a_mask_equals_the_integral_over_the_samples_that_exist():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 96, 16, generator=g)  # [T, N, D]
    mask = torch.ones(2, 96, dtype=torch.bool)
    mask[0, 60:] = False
    mask[1, ::3] = False
    x[~mask] = 40.0  # padding garbage that must not count
    got = SIGReg(num_directions=32)(x, mask, torch.Generator().manual_seed(2)).item()
    directions = _sigreg_directions(16, 32, seed=2)
    expected = sum(_epps_pulley(x[t][mask[t]], directions, 6001) for t in range(2)) / 2
    assert got == pytest.approx(expected, rel=1e-3)


# ---- B5: every input is checked against input_features ---------------------------------------
CAM = CAMS[0]


def _to_uint8(images: torch.Tensor) -> torch.Tensor:
    return (images * 255).round().to(torch.uint8)


@pytest.mark.parametrize(
    ("key", "bad", "match"),
    [
        # 64-px frames into a 32-px critic gave values silently (global average pooling).
        (CAM, lambda x: torch.rand(*x.shape[:2], 3, 64, 64), r"observation\.images\.front: .*\[3, 32, 32\], got \[4, 11, 3, 64, 64\].*Resize the frames to 32x32"),
        (CAM, lambda x: x[:, :, :1], r"observation\.images\.front: .*\[3, 32, 32\], got \[4, 11, 1, 32, 32\].*3-channel"),
        (CAM, lambda x: x.permute(0, 1, 3, 4, 2), r"observation\.images\.front: .*channel-last.*permute"),
        (CAM, lambda x: x * 255, r"observation\.images\.front: float images must be in \[0, 1\]"),
        (CAM, lambda x: _to_uint8(x).long(), r"observation\.images\.front: images must be uint8"),
        ("observation.state", lambda x: torch.randn(*x.shape[:2], 6), r"observation\.state: .*\[4\], got \[4, 11, 6\]"),
    ],
    ids=["64px", "1-channel", "channel-last", "float-0-255", "int64", "state-6"],
)
def test_compute_reward_refuses_observations_unlike_the_training_data(key, bad, match):
    critic = make_critic()
    batch = make_batch(critic)
    with pytest.raises(ValueError, match=match):
        critic.compute_reward(dict(batch, **{key: bad(batch[key])}))


def test_uint8_frames_give_the_values_of_the_same_frames_in_0_1():
    critic = make_critic(CAMS)
    batch = make_batch(critic)
    as_uint8 = {c: _to_uint8(batch[c]) for c in CAMS}
    as_float = {c: v.float() / 255 for c, v in as_uint8.items()}
    v_uint8 = critic.compute_reward(dict(batch, **as_uint8))
    torch.testing.assert_close(v_uint8, critic.compute_reward(dict(batch, **as_float)), rtol=0, atol=0)
    assert torch.allclose(v_uint8, critic.compute_reward(batch), atol=1e-2)  # and close to the unrounded frames


def test_image_size_resizes_height_and_width():
    # A camera as wide as image_size but taller: the width-only check left it at 48x32.
    critic = make_critic(image_size=32, input_features={
        CAM: PolicyFeature(FeatureType.VISUAL, (3, 48, 32)), "action": PolicyFeature(FeatureType.ACTION, (2,))})
    seen = []
    critic.model.obs_encoder.encoder.register_forward_pre_hook(lambda _m, args: seen.append(tuple(args[0].shape[-2:])))
    critic.compute_reward({CAM: torch.rand(2, 3, 3, 48, 32), "task": TASKS[0]})
    assert seen == [(32, 32)]
    # The input itself must still be the dataset's 48x32: image_size does not widen what it accepts.
    with pytest.raises(ValueError, match=r"observation\.images\.front: .*\[3, 48, 32\]"):
        critic.compute_reward({CAM: torch.rand(2, 3, 3, 32, 32), "task": TASKS[0]})


def _meta_features(camera_shape=(32, 32, 3), camera_dtype="video", state_shape=(4,)) -> dict:
    """LeRobot `meta.features` of a returns-labelled dataset: images [H, W, C], state [n]."""
    from lerobot_wcm.constants import EPISODE_SUCCESS_KEY, RETURN_KEY

    def vector(n: int) -> dict:
        return {"dtype": "float32", "shape": [n], "names": None}

    return {
        CAM: {"dtype": camera_dtype, "shape": list(camera_shape), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": list(state_shape), "names": None},
        "action": vector(2), RETURN_KEY: vector(1), EPISODE_SUCCESS_KEY: {"dtype": "bool", "shape": [1], "names": None},
    }


@pytest.mark.parametrize(
    ("features", "match"),
    [
        ({"camera_shape": (64, 64, 3)}, r"observation\.images\.front: .*\[3, 32, 32\], got \[3, 64, 64\]"),
        ({"camera_shape": (32, 32, 1)}, r"observation\.images\.front: .*\[3, 32, 32\], got \[1, 32, 32\]"),
        ({"camera_dtype": "float32"}, r"observation\.images\.front: the critic reads it as a camera"),
        ({"state_shape": (6,)}, r"observation\.state: .*\[4\], got \[6\]"),
    ],
    ids=["64px", "1-channel", "camera-not-image", "state-6"],
)
def test_check_dataset_fits_critic_compares_shapes(features, match):
    from lerobot_wcm.evaluation.values import check_dataset_fits_critic

    critic = make_critic()
    check_dataset_fits_critic(critic, _meta_features())  # the dataset it was made from fits
    with pytest.raises(ValueError, match=match):
        check_dataset_fits_critic(critic, _meta_features(**features))


def test_two_hot_puts_the_target_on_its_two_nearest_bins():
    from lerobot_wcm.critic.value_head import two_hot

    support = torch.linspace(-1, 1, 201)
    target = torch.tensor([-1.0, -0.3337, 0.0, 0.5, 0.99999, 1.0, 3.0, -7.0])
    weights = two_hot(target, support)
    assert weights.shape == (8, 201) and (weights >= 0).all()
    assert torch.allclose(weights.sum(-1), torch.ones(8))
    assert ((weights > 0).sum(-1) <= 2).all()
    # The expectation is the target itself, clamped to the support's range.
    assert torch.allclose(weights @ support, target.clamp(-1, 1), atol=1e-6)
    assert weights[2, 100] == 1.0  # 0.0 sits exactly on the middle bin


def test_categorical_value_head_trains_on_the_two_hot_cross_entropy(tmp_path):
    from lerobot_wcm.critic.value_head import two_hot

    critic = make_critic(value_head="categorical", value_bins=51)
    batch = make_batch(critic)
    obs, tasks, valid = critic._prepare(batch)
    w = critic.config.chunk_size + 1
    returns = critic.window_returns(batch["return"], tasks, w)
    out = critic.model(obs, tasks, valid, batch["action"], returns=returns)
    logits = critic.model.value_head.outputs(out.h)
    assert logits.shape == (4, w, 51) and out.value.shape == (4, w)
    support = critic.model.value_head.support
    assert torch.allclose(out.value, logits.softmax(-1) @ support)
    assert (out.value.abs() <= 1).all()
    expected = -(two_hot(returns, support) * logits.log_softmax(-1)).sum(-1).mean()
    assert torch.allclose(out.loss_value, expected, atol=1e-5)
    # The value still ignores the action.
    other = critic.model(obs, tasks, valid, torch.randn_like(batch["action"])).value
    assert torch.equal(out.value, other)
    # It learns: a few steps on one batch bring V closer to the returns than at the start. (This
    # synthetic batch's later windows step past +1, which no real return does: the head clamps.)
    target = returns.clamp(-1, 1)
    err0 = (out.value - target).abs().mean()
    fit(critic, batch, torch.optim.Adam(critic.parameters(), lr=3e-3), steps=60)
    after = critic.model(obs, tasks, valid).value
    assert (after - target).abs().mean() < 0.25 * err0
    # The support is rebuilt from the config, so a checkpoint round-trips exactly.
    critic.save_pretrained(tmp_path)
    loaded = WCMRewardModel.from_pretrained(tmp_path).eval()
    assert torch.equal(loaded.compute_reward(batch), critic.compute_reward(batch))


def test_value_head_settings_are_checked():
    with pytest.raises(ValueError, match="value_head must be one of"):
        make_critic(value_head="huber")
    with pytest.raises(ValueError, match="value_bins must be >= 2"):
        make_critic(value_head="categorical", value_bins=1)
