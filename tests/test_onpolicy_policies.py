"""Stochastic policy adapters for PPO (lerobot_wcm.rl.onpolicy.policies): Flow-SDE over tiny π0.5 / π0,
a learned Gaussian over a tiny ACT, and make_adapter's choice and refusals."""

from __future__ import annotations

import importlib
import math
from types import SimpleNamespace
from unittest import mock

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from torch.distributions import Normal

from lerobot_wcm.rl.onpolicy import flow_sde, ppo
from lerobot_wcm.rl.onpolicy.policies import (
    FlowSDEAdapter,
    GaussianAdapter,
    RolloutSample,
    make_adapter,
)

CAMERA = "observation.images.top"
TASK = "reach the red target"
STATS = {
    key: {"mean": torch.zeros(2), "std": torch.ones(2), "min": -torch.ones(2), "max": torch.ones(2),
          "q01": -torch.ones(2), "q99": torch.ones(2)}
    for key in ("observation.state", "action")
}  # fmt: skip
# 4 denoising steps, so that the stochastic index takes the values 0, 1 and 2.
PI_FLAGS = {"num_inference_steps": 4}


def _pi_features() -> tuple[dict, dict]:
    inputs = {
        CAMERA: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    }
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def _pi(policy_type: str, tokenizer, **flags):
    """A tiny stock π0 / π0.5 (under the tiny_pi patches) and its preprocessor on the local tokenizer."""
    from lerobot.policies.pi0 import PI0Config, PI0Policy, make_pi0_pre_post_processors
    from lerobot.policies.pi05 import PI05Config, PI05Policy, make_pi05_pre_post_processors
    from lerobot.processor import TokenizerProcessorStep
    from tiny_models import TINY_PI_FLAGS

    config_cls, policy_cls, make_processors = {
        "pi05": (PI05Config, PI05Policy, make_pi05_pre_post_processors),
        "pi0": (PI0Config, PI0Policy, make_pi0_pre_post_processors),
    }[policy_type]
    inputs, outputs = _pi_features()
    config = config_cls(
        **{**TINY_PI_FLAGS, **PI_FLAGS, **flags}, input_features=inputs, output_features=outputs
    )
    torch.manual_seed(0)
    policy = policy_cls(config)

    def local_tokenizer(**kw):
        return TokenizerProcessorStep(**{**kw, "tokenizer_name": str(tokenizer)})

    with mock.patch.object(
        importlib.import_module(make_processors.__module__), "TokenizerProcessorStep", local_tokenizer
    ):
        pre, _ = make_processors(config, STATS)
    return policy, pre


def _obs(bsize: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        CAMERA: torch.rand(bsize, 3, 32, 32, generator=g),
        "observation.state": torch.rand(bsize, 2, generator=g) * 2 - 1,
        "task": [TASK] * bsize,
    }


@pytest.fixture(scope="module", params=["pi05", "pi0"])
def pi(request, tiny_pi, tokenizer):
    policy, pre = _pi(request.param, tokenizer)
    return SimpleNamespace(
        policy=policy, adapter=make_adapter(policy), batch=pre(_obs(2)), batch4=pre(_obs(4, seed=1))
    )


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --------------------------------------------------------------------------------------- Flow-SDE


def test_flow_sde_rollout_shapes_and_first_ratio_is_one(pi):
    adapter, batch = pi.adapter, pi.batch
    assert isinstance(adapter, FlowSDEAdapter) and adapter.num_steps == 4 and adapter.noise_level == 0.5
    sample = adapter.rollout(batch, _gen(0))
    assert sample.action.shape == (2, 4, 2) and sample.logprob.shape == (2, 4, 8)
    assert sample.chain.shape == (2, 5, 4, 8) and sample.stochastic_index.shape == (2,)
    assert sample.features.shape == (2, adapter.feature_dim) == (2, 64)
    assert ((sample.stochastic_index >= 0) & (sample.stochastic_index <= 2)).all()
    assert torch.equal(sample.action, sample.chain[:, -1, :, :2]) and not sample.logprob.requires_grad
    # Same generator seed, same sample; another seed, another one.
    again = adapter.rollout(batch, _gen(0))
    assert all(torch.equal(a, b) for a, b in zip(vars(sample).values(), vars(again).values(), strict=True))
    assert not torch.equal(adapter.rollout(batch, _gen(1)).action, sample.action)

    new = adapter.logprob(batch, sample)
    assert new.requires_grad and new.shape == sample.logprob.shape
    torch.testing.assert_close(new.detach(), sample.logprob, rtol=0, atol=1e-6)
    ratio = torch.exp(adapter.chunk_logprob(new) - adapter.chunk_logprob(sample.logprob))
    torch.testing.assert_close(ratio.detach(), torch.ones(2), rtol=0, atol=1e-6)
    _, stats = ppo.policy_loss(
        adapter.chunk_logprob(new), adapter.chunk_logprob(sample.logprob), torch.tensor([1.0, -1.0])
    )
    assert abs(stats["ratio_mean"].item() - 1) < 1e-6 and stats["clip_fraction"].item() == 0
    # The chunk log-prob counts the executed steps and the env's action dims only.
    assert torch.equal(adapter.chunk_logprob(sample.logprob), sample.logprob[:, :4, :2].sum((1, 2)))


def test_act_is_the_policys_own_ode_sampler(pi):
    adapter, policy, batch = pi.adapter, pi.policy, pi.batch
    noise = torch.randn(2, 4, 8, generator=_gen(3))
    act = adapter.act(batch, noise=noise.clone())
    assert act.shape == (2, 4, 2)
    torch.testing.assert_close(
        act, policy.predict_action_chunk(batch, noise=noise.clone()), rtol=0, atol=1e-6
    )
    assert torch.equal(adapter.act(batch, noise=noise.clone()), act)  # deterministic
    # Without noise it draws as predict_action_chunk does (the policy's sample_noise, global RNG).
    torch.manual_seed(7)
    drawn = adapter.act(batch)
    torch.manual_seed(7)
    torch.testing.assert_close(drawn, policy.predict_action_chunk(batch), rtol=0, atol=1e-6)
    assert torch.equal(adapter.act(batch, generator=_gen(5)), adapter.act(batch, generator=_gen(5)))


def test_rollout_leaves_the_ode_only_at_its_stochastic_step(pi):
    adapter, batch = pi.adapter, pi.batch4
    sample = adapter.rollout(batch, _gen(2))
    index = sample.stochastic_index
    assert len(set(index.tolist())) > 1  # the seed gives several indices
    with torch.no_grad():
        _, ode, _ = flow_sde.sample_chain(adapter.denoiser(batch), sample.chain[:, 0], adapter.num_steps)
    for b, k in enumerate(index.tolist()):
        assert torch.equal(sample.chain[b, : k + 1], ode[b, : k + 1])  # the plain ODE up to step k
        assert not torch.allclose(sample.chain[b, k + 1], ode[b, k + 1], atol=1e-3)  # the Gaussian draw
    # With a vanishing noise level the Flow-SDE sample is the ODE sample of the same noise.
    quiet = FlowSDEAdapter(pi.policy, noise_level=1e-7)
    near = quiet.rollout(batch, _gen(2))
    assert torch.equal(near.stochastic_index, index)
    torch.testing.assert_close(near.action, adapter.act(batch, noise=near.chain[:, 0]), rtol=0, atol=1e-5)


def test_flow_sde_logprob_gradients_reach_the_policy(pi):
    adapter, policy = pi.adapter, pi.policy
    sample = adapter.rollout(pi.batch, _gen(0))
    policy.zero_grad()
    adapter.chunk_logprob(adapter.logprob(pi.batch, sample)).sum().backward()
    model = policy.model.paligemma_with_expert

    def reached(module: torch.nn.Module) -> bool:
        return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())

    # The action expert and projections, and the VLM and vision tower through the prefix KV cache.
    vlm = model.paligemma.model
    for part in (policy.model.action_out_proj, policy.model.action_in_proj, model.gemma_expert,
                 vlm.language_model.layers, vlm.vision_tower):  # fmt: skip
        assert reached(part), part.__class__.__name__
    policy.zero_grad()
    # Changed weights, another log-prob (the recomputation reads the current policy, not the rollout).
    bias = policy.model.action_out_proj.bias
    with torch.no_grad():
        bias += 0.1
        moved = adapter.logprob(pi.batch, sample)
        bias -= 0.1
    assert not torch.allclose(moved, sample.logprob, atol=1e-3)


def test_features_are_the_vla_prefix_mean(pi):
    from lerobot_wcm.critic.vla_prefix import prefix_pass

    adapter, batch = pi.adapter, pi.batch
    features = adapter.features(batch)
    assert features.shape == (2, 64) and not features.requires_grad
    torch.testing.assert_close(adapter.rollout(batch, _gen(0)).features, features, rtol=0, atol=0)
    # The critic encoder's own prefix pass and mean pooling on the same loaded policy.
    with torch.no_grad():
        out, valid, _, _, _ = prefix_pass(pi.policy, batch)
    w = valid.float().unsqueeze(-1)
    torch.testing.assert_close(features, (out.float() * w).sum(1) / w.sum(1), rtol=0, atol=1e-5)


def test_rollout_samples_index_and_concatenate(pi):
    a, b = pi.adapter.rollout(pi.batch, _gen(0)), pi.adapter.rollout(pi.batch, _gen(1))
    both = RolloutSample.cat([a, b])
    assert len(both) == 4 and both.chain.shape == (4, 5, 4, 8)
    part = both[torch.tensor([3, 0])]
    assert torch.equal(part.chain[0], b.chain[1]) and torch.equal(
        part.stochastic_index[1], a.stochastic_index[0]
    )


# ------------------------------------------------------------------------------- Flow-SDE, SmolVLA


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    """A tiny stock SmolVLA on a local SmolVLM (tests/tiny_models), loaded as a user loads one."""
    from tiny_models import save_tiny_smolvla_vla, save_tiny_smolvlm

    from lerobot_wcm.rl.rollouts import load_policy

    root = tmp_path_factory.mktemp("smolvla")
    path = save_tiny_smolvla_vla(root / "policy", save_tiny_smolvlm(root / "vlm"), cameras=(CAMERA,), num_steps=4)
    policy, pre, _ = load_policy(str(path), "cpu")
    return SimpleNamespace(policy=policy, adapter=make_adapter(policy), batch=pre(_obs(2)))


def test_smolvla_flow_sde_first_ratio_ode_and_gradients(smolvla):
    from lerobot_wcm.critic.vla_prefix import prefix_pass

    adapter, policy, batch = smolvla.adapter, smolvla.policy, smolvla.batch
    assert isinstance(adapter, FlowSDEAdapter) and adapter.num_steps == 4 and not adapter.reads_state
    sample = adapter.rollout(batch, _gen(0))
    assert sample.action.shape == (2, 4, 2) and sample.chain.shape == (2, 5, 4, 8)
    new = adapter.logprob(batch, sample)
    torch.testing.assert_close(new.detach(), sample.logprob, rtol=0, atol=1e-6)  # the first ratio is 1
    # The plain ODE is SmolVLA's own sampler; the features are its prefix's image + language mean.
    noise = torch.randn(2, 4, 8, generator=_gen(3))
    torch.testing.assert_close(adapter.act(batch, noise=noise.clone()),
                               policy.predict_action_chunk(batch, noise=noise.clone()), rtol=0, atol=1e-6)  # fmt: skip
    with torch.no_grad():
        prefix = prefix_pass(policy, batch)
    w = prefix.valid.float().unsqueeze(-1)
    assert not torch.equal(prefix.valid, prefix.pad)  # the state token is in the prefix, not pooled
    torch.testing.assert_close(sample.features, (prefix.out.float() * w).sum(1) / w.sum(1), rtol=0, atol=1e-5)
    policy.zero_grad()
    adapter.chunk_logprob(new).sum().backward()
    for part in (policy.model.action_out_proj, policy.model.vlm_with_expert.lm_expert, policy.model.state_proj):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters()), part
    policy.zero_grad()


def test_smolvla_settings_that_change_the_sampler_are_refused(smolvla):
    policy = smolvla.policy
    for field_name, match in (("use_cache", "use_cache=True"), ("adapt_to_pi_aloha", "adapt_to_pi_aloha")):
        old = getattr(policy.config, field_name)
        setattr(policy.config, field_name, not old)
        try:
            with pytest.raises(ValueError, match=match):
                make_adapter(policy)
        finally:
            setattr(policy.config, field_name, old)


# --------------------------------------------------------------------------------------- Gaussian


def _act(policy_type: str = "act"):
    from lerobot.policies.factory import get_policy_class, make_policy_config

    cfg = make_policy_config(
        policy_type, pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64,
        latent_dim=8, n_encoder_layers=1, n_decoder_layers=1, chunk_size=4, n_action_steps=3, device="cpu",
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (3,)),
                        "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )  # fmt: skip
    torch.manual_seed(0)
    return get_policy_class(policy_type)(cfg)


@pytest.fixture(scope="module")
def act():
    g = _gen(0)
    batch = {
        "observation.state": torch.randn(2, 3, generator=g),
        CAMERA: torch.rand(2, 3, 32, 32, generator=g),
    }
    return SimpleNamespace(policy=_act(), batch=batch)


def test_gaussian_rollout_logprob_and_first_ratio(act):
    adapter = make_adapter(act.policy, init_std=0.3)
    assert isinstance(adapter, GaussianAdapter) and adapter.executed_steps == 3
    torch.testing.assert_close(adapter.log_std.detach(), torch.full((2,), math.log(0.3)))
    sample = adapter.rollout(act.batch, _gen(0))
    assert sample.action.shape == sample.logprob.shape == (2, 4, 2) and sample.chain is None
    mean = act.policy.predict_action_chunk(act.batch)
    expected = Normal(mean, torch.full_like(mean, 0.3)).log_prob(sample.action)
    torch.testing.assert_close(sample.logprob, expected, rtol=0, atol=1e-6)
    assert not torch.allclose(sample.action, mean, atol=1e-2)
    # The update's log-prob, also with the policy left in train mode (dropout and ACT's VAE path off).
    act.policy.train()
    new = adapter.logprob(act.batch, sample)
    assert act.policy.training and new.requires_grad
    torch.testing.assert_close(new.detach(), sample.logprob, rtol=0, atol=0)
    ratio = torch.exp(adapter.chunk_logprob(new) - adapter.chunk_logprob(sample.logprob))
    torch.testing.assert_close(ratio.detach(), torch.ones(2), rtol=0, atol=1e-6)
    assert torch.equal(adapter.chunk_logprob(sample.logprob), sample.logprob[:, :3].sum((1, 2)))


def test_gaussian_act_is_the_mean_and_gradients_reach_policy_and_log_std(act):
    adapter = GaussianAdapter(act.policy)
    act_out = adapter.act(act.batch)
    assert torch.equal(act_out, act.policy.predict_action_chunk(act.batch))
    assert torch.equal(adapter.act(act.batch), act_out)
    sample = adapter.rollout(act.batch, _gen(1))
    act.policy.zero_grad()
    adapter.logprob(act.batch, sample).sum().backward()
    # d/dlog σ Σ log N(a; μ, σ²) = Σ ((a − μ)²/σ² − 1) per action dim.
    z2 = ((sample.action - act_out) / 0.5) ** 2
    torch.testing.assert_close(adapter.log_std.grad, (z2 - 1).sum((0, 1)), rtol=1e-5, atol=1e-5)
    grads = [p.grad for p in act.policy.model.action_head.parameters()] + [
        p.grad for p in act.policy.model.decoder.parameters()
    ]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    torch.testing.assert_close(adapter.entropy().detach(), Normal(0.0, torch.full((2,), 0.5)).entropy())
    act.policy.zero_grad()


def test_weighted_act_gets_a_gaussian_adapter():
    import lerobot_wcm.rl.weighted.configuration_weighted  # noqa: F401  (registers weighted_act)

    assert isinstance(make_adapter(_act("weighted_act")), GaussianAdapter)


# ---------------------------------------------------------------------------------- make_adapter


def test_make_adapter_takes_recap_subclasses_and_refuses_guided_sampling(tiny_pi, tokenizer):
    from tiny_models import TINY_PI_FLAGS

    from lerobot_wcm.rl.recap.configuration_recap import RecapPI05Config
    from lerobot_wcm.rl.recap.modeling_recap import RecapPI05Policy

    inputs, outputs = _pi_features()

    def recap(**fields):
        cfg = RecapPI05Config(**TINY_PI_FLAGS, tokenizer_name=str(tokenizer), input_features=inputs,
                              output_features=outputs, **fields)  # fmt: skip
        return RecapPI05Policy(cfg)

    policy = recap()
    assert isinstance(make_adapter(policy, noise_level=0.3), FlowSDEAdapter)
    with pytest.raises(ValueError, match="num_steps >= 2"):
        make_adapter(policy, num_steps=1)
    policy.config.cfg_beta = 2.0
    with pytest.raises(ValueError, match="cfg_beta=2.0.*cfg_beta=1"):
        make_adapter(policy)


@pytest.mark.parametrize("policy_type", ["diffusion", "vqbet"])
def test_make_adapter_refuses_policies_without_a_log_prob(policy_type):
    from lerobot.policies.factory import make_policy_config

    policy = SimpleNamespace(config=make_policy_config(policy_type, device="cpu"))
    with pytest.raises(ValueError, match=f"{policy_type!r}.*no stochastic head or log-prob") as err:
        make_adapter(policy)
    assert "pi0" in str(err.value) and "smolvla" in str(err.value) and "act" in str(err.value)
