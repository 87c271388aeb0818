"""The on-policy critics (`--critic.type=wcm|mlp`): windows, streaming, masking, a small training run."""

from __future__ import annotations

import pytest
import torch

from lerobot_wcm.rl.onpolicy import ppo
from lerobot_wcm.rl.onpolicy.critics import (
    MLPCritic,
    StreamingFeatureCritic,
    WCMCritic,
    make_critic,
)

F, A, K, DIM = 16, 6, 3, 32


def _wcm(seed: int = 0, lambda_pred: float = 0.4, history: int = K) -> WCMCritic:
    torch.manual_seed(seed)
    return WCMCritic(
        F, A, history=history, dim=DIM, n_heads=4, n_layers=1, dim_feedforward=64,
        value_hidden_dim=DIM, action_hidden_dim=DIM, lambda_pred=lambda_pred,
    )  # fmt: skip


def _trained_world_head(critic: WCMCritic) -> WCMCritic:
    """The world head starts at "next = current" (a zero output layer), blind to the action; open it."""
    with torch.no_grad():
        torch.nn.init.normal_(critic.model.world_head.out.weight, std=0.1)
    return critic


def _mlp(seed: int = 0) -> MLPCritic:
    torch.manual_seed(seed)
    return MLPCritic(F, hidden_sizes=(64, 32))


def _pad_history(x: torch.Tensor, k: int, value=0.0) -> torch.Tensor:
    """Prepend K-1 padded decisions along dim 1."""
    pad = torch.full((x.shape[0], k - 1, *x.shape[2:]), value, dtype=x.dtype)
    return torch.cat([pad, x], dim=1)


@pytest.mark.parametrize("kind", ["wcm", "mlp"])
def test_streaming_equals_full_windows_with_resets_inside_the_vector(kind):
    critic = _wcm() if kind == "wcm" else _mlp()
    n, t = 4, 12
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(n, t, F, generator=g)
    first = torch.zeros(n, t, dtype=torch.bool)
    first[:, 0] = True
    # Episodes end at different steps in each env (autoreset: the next decision is a first).
    for env, starts in enumerate([[5], [2, 9], [], [1, 2, 7, 8]]):
        first[env, starts] = True
    k = critic.history
    full = critic.values(
        _pad_history(feats, k),
        _pad_history(torch.ones(n, t, dtype=torch.bool), k, False),
        _pad_history(first, k, False),
    )
    assert full.shape == (n, t)
    stream = StreamingFeatureCritic(critic, num_envs=n)
    streamed = torch.stack([stream.step(feats[:, i], first[:, i]) for i in range(t)], dim=1)
    torch.testing.assert_close(streamed, full, atol=1e-5, rtol=1e-5)
    if kind == "wcm":
        # The resets matter: without them the windows read the previous episode's decisions.
        no_reset = critic.values(
            _pad_history(feats, k), _pad_history(torch.ones(n, t, dtype=torch.bool), k, False)
        )
        changed = ~torch.isclose(no_reset, full, atol=1e-5)
        assert changed[1, 3] and changed[3, 2] and changed[0, 6]
        assert not changed[2].any()  # env 2 has no reset inside the rollout
        # A reset of the whole stream clears every env.
        stream.reset()
        again = stream.step(feats[:, 0], torch.zeros(n, dtype=torch.bool))
        torch.testing.assert_close(again, full[:, 0], atol=1e-5, rtol=1e-5)


def test_values_do_not_depend_on_actions():
    critic = _trained_world_head(_wcm())
    feats = torch.randn(2, 7, F)
    actions = torch.randn(2, 6, A, requires_grad=True)
    out = critic.run(feats, actions=actions)
    assert out.z_pred is not None
    grad = torch.autograd.grad(out.values.sum(), actions, allow_unused=True)[0]
    assert grad is None or torch.count_nonzero(grad) == 0
    torch.testing.assert_close(out.values, critic.values(feats))
    torch.testing.assert_close(out.values, critic.run(feats, actions=torch.randn(2, 6, A) * 10).values)
    # The world head does read them.
    grad_pred = torch.autograd.grad(out.z_pred.sum(), actions)[0]
    assert torch.count_nonzero(grad_pred) > 0


def test_padding_and_earlier_episodes_do_not_change_values():
    critic = _wcm()
    feats = torch.randn(3, 8, F)
    valid = torch.ones(3, 8, dtype=torch.bool)
    valid[0, :2] = False  # padding before row 0's episode start
    first = torch.zeros(3, 8, dtype=torch.bool)
    first[1, 4] = True  # row 1: a new episode from decision 4
    v = critic.values(feats, valid, first)
    changed = feats.clone()
    changed[0, :2] = float("nan")  # padded frames: any content, NaN included
    changed[1, 2:4] = torch.randn(2, F) * 5  # the previous episode's last decisions
    v2 = critic.values(changed, valid, first)
    torch.testing.assert_close(v2[0], v[0])
    torch.testing.assert_close(v2[1, 4 - (K - 1) :], v[1, 4 - (K - 1) :])  # windows ending at decisions >= 4
    assert not torch.allclose(v2[1, : 4 - (K - 1)], v[1, : 4 - (K - 1)])  # those in the old episode do change
    torch.testing.assert_close(v2[2], v[2])


def test_mlp_ignores_history_and_wcm_does_not():
    feats = torch.randn(2, 6, F)
    older = feats.clone()
    older[:, 4] = torch.randn(2, F)  # the decision before the last
    mlp, wcm = _mlp(), _wcm()
    torch.testing.assert_close(mlp.values(older)[:, -1], mlp.values(feats)[:, -1])
    assert not torch.allclose(wcm.values(older)[:, -1], wcm.values(feats)[:, -1], atol=1e-4)
    # A history of one decision is single-frame as well.
    wcm1 = _wcm(history=1)
    torch.testing.assert_close(wcm1.values(older)[:, -1], wcm1.values(feats)[:, -1])


def test_prediction_loss_is_masked_across_episode_boundaries():
    critic = _trained_world_head(_wcm(lambda_pred=1.0))
    b, t = 2, 8
    feats, actions = torch.randn(b, t, F), torch.randn(b, t - 1, A)
    first = torch.zeros(b, t, dtype=torch.bool)
    first[0, 5] = True  # decision 5 of row 0 starts an episode: the chunk at 4 crossed the boundary
    w = t - K + 1
    returns, old = torch.randn(b, w), torch.zeros(b, w)
    out = critic.run(feats, None, first, actions)
    assert out.pred_valid.shape == (b, w - 1)
    assert not out.pred_valid[0, 4 - (K - 1)] and out.pred_valid[0].sum() == w - 2 and out.pred_valid[1].all()
    loss, stats = critic.loss(feats, None, returns, old, actions, first, value_clip=None)
    # The chunk executed across the boundary does not reach the loss; the others do.
    crossed = actions.clone()
    crossed[0, 4] = torch.randn(A) * 10
    torch.testing.assert_close(
        critic.loss(feats, None, returns, old, crossed, first, value_clip=None)[0], loss
    )
    other = actions.clone()
    other[0, 3] = torch.randn(A) * 10
    assert not torch.isclose(critic.loss(feats, None, returns, old, other, first, value_clip=None)[0], loss)
    # Total = PPO value loss + lambda * masked prediction MSE.
    vloss, _ = ppo.value_loss(out.values, old, returns, clip=None)
    err = (out.z_pred - out.z_target).square().mean(-1)
    pred = err[out.pred_valid].mean()
    torch.testing.assert_close(stats["pred_loss"], pred.detach())
    torch.testing.assert_close(loss, vloss + pred)
    # Without the flag the crossing chunk is a target like any other.
    assert not torch.isclose(critic.loss(feats, None, returns, old, crossed, None, value_clip=None)[0], loss)


def test_mlp_loss_is_the_ppo_value_loss():
    critic = _mlp()
    feats = torch.randn(4, 5, F)
    valid = torch.ones(4, 5, dtype=torch.bool)
    valid[0, :2] = False
    returns, old = torch.randn(4, 5), torch.randn(4, 5)
    loss, stats = critic.loss(feats, valid, returns, old)
    expected, _ = ppo.value_loss(critic.values(feats, valid), old, returns, mask=valid)
    torch.testing.assert_close(loss, expected)
    assert "pred_loss" not in stats


def _partially_observed_batch(g: torch.Generator, b: int, t: int, u: torch.Tensor):
    """i.i.d. features; the return of decision t is a function of decision t-1's features only."""
    feats = torch.randn(b, t, F, generator=g)
    actions = torch.randn(b, t - 1, A, generator=g)
    returns = torch.tanh(feats[:, :-1] @ u)  # G_t for t = 1..T-1
    return feats, actions, returns


def test_wcm_beats_mlp_on_a_partially_observed_task():
    g = torch.Generator().manual_seed(0)
    u = torch.randn(F, generator=g) / F**0.5 * 2
    t = K - 1 + 6  # windows end at decisions K-1..T-1, all of which have a predecessor
    wcm, mlp = _wcm(seed=1), _mlp(seed=1)
    opts = {c: torch.optim.Adam(c.parameters(), lr=3e-3) for c in (wcm, mlp)}
    for _ in range(40):
        feats, actions, returns = _partially_observed_batch(g, 64, t, u)
        target = returns[:, K - 2 :]  # [B, W]
        for critic, opt in opts.items():
            # The MLP reads decisions K-1..T-1 alone; WCM reads them with their K-1 predecessors.
            x = feats if critic is wcm else feats[:, K - 1 :]
            loss, _ = critic.loss(x, None, target, torch.zeros_like(target), actions, value_clip=None)
            opt.zero_grad()
            loss.backward()
            opt.step()
    feats, actions, returns = _partially_observed_batch(torch.Generator().manual_seed(99), 256, t, u)
    target = returns[:, K - 2 :]
    with torch.no_grad():
        mse_wcm = (wcm.values(feats) - target).square().mean().item()
        mse_mlp = (mlp.values(feats[:, K - 1 :]) - target).square().mean().item()
    var = target.var().item()
    # The single-frame MLP cannot see the decision the return depends on; WCM's history can.
    assert mse_mlp > 0.8 * var, (mse_mlp, var)
    assert mse_wcm < 0.5 * mse_mlp, (mse_wcm, mse_mlp, var)


def test_bad_inputs_are_refused():
    wcm, mlp = _wcm(), _mlp()
    with pytest.raises(ValueError, match="do not match the policy's"):
        wcm.values(torch.randn(2, 4, F + 1))
    with pytest.raises(ValueError, match="do not match the policy's"):
        mlp.values(torch.randn(2, 4, F - 1))
    with pytest.raises(ValueError, match="do not match the policy's"):
        StreamingFeatureCritic(wcm, 2).step(torch.randn(2, 8))
    with pytest.raises(ValueError, match="must be >= 1"):
        WCMCritic(F, A, history=0)
    nan = torch.randn(2, 4, F)
    nan[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        wcm.values(nan)
    with pytest.raises(ValueError, match="NaN"):
        StreamingFeatureCritic(mlp, 2).step(nan[:, 3])
    with pytest.raises(ValueError, match="a window needs K=3"):
        wcm.values(torch.randn(2, 2, F))
    with pytest.raises(ValueError, match="actions have width"):
        wcm.loss(torch.randn(2, 5, F), None, torch.zeros(2, 3), torch.zeros(2, 3), torch.randn(2, 4, A + 1))
    with pytest.raises(ValueError, match="returns has shape"):
        wcm.loss(torch.randn(2, 5, F), None, torch.zeros(2, 5), torch.zeros(2, 5), torch.randn(2, 4, A))
    with pytest.raises(ValueError, match="valid has shape"):
        mlp.values(torch.randn(2, 4, F), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="one of"):
        make_critic("lstm", F)
    with pytest.raises(ValueError, match="action_dim"):
        make_critic("wcm", F)
    assert isinstance(make_critic("mlp", F, hidden_sizes=(8,)), MLPCritic)
