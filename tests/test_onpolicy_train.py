"""`lerobot-wcm train-onpolicy` end to end: a tiny Gaussian ACT on LeRobot's MetaWorld env (2 envs, a few
decisions, 2 PPO iterations), its checkpoints reloading, and the trainer's refusals."""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("metaworld")

from lerobot_wcm.rl.onpolicy import train as T  # noqa: E402

STATS = {
    key: {"mean": torch.zeros(4), "std": torch.ones(4), "min": -torch.ones(4), "max": torch.ones(4)}
    for key in ("observation.state", "action")
}
ENV = ["--env.type=metaworld", "--env.task=metaworld-reach-v3"]


def _save_act(root: Path, action_dim: int = 4, policy_type: str = "act", image: bool = True) -> Path:
    """A tiny ACT (or weighted_act) with its processors; MetaWorld's inputs, or state-only ones."""
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors

    second = (
        {"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 480, 480))} if image
        else {"observation.environment_state": PolicyFeature(FeatureType.ENV, (2,))}
    )  # fmt: skip
    cfg = make_policy_config(
        policy_type, pretrained_backbone_weights=None, dim_model=16, n_heads=2, dim_feedforward=32,
        latent_dim=8, n_encoder_layers=1, n_decoder_layers=1, chunk_size=4, n_action_steps=2, device="cpu",
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,)), **second},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )  # fmt: skip
    torch.manual_seed(0)
    policy = get_policy_class(policy_type)(cfg)
    stats = {k: {s: v[:action_dim] for s, v in d.items()} if k == "action" else d for k, d in STATS.items()}
    stats["observation.environment_state"] = {s: v[:2] for s, v in STATS["observation.state"].items()}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(root)
    pre.save_pretrained(root)
    post.save_pretrained(root)
    return root


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ppo")
    policy_path = _save_act(tmp / "act")
    out = tmp / "out"
    argv = [
        f"--policy.path={policy_path}", *ENV, "--critic.type=wcm", "--critic.dim=16", "--critic.n_heads=2",
        "--critic.n_layers=1", "--critic.history=2", "--num_envs=2", "--rollout_steps=3", "--iterations=2",
        "--update_epochs=2", "--num_minibatches=2", "--max_episode_steps=5", f"--output_dir={out}",
    ]  # fmt: skip
    cfg = __import__("draccus").parse(T.TrainOnPolicyConfig, args=argv)
    stats, _, critic = T.train(cfg, return_models=True)
    return out, stats, policy_path, critic


def test_runs_logs_and_writes_checkpoints(run):
    out, stats, _, _ = run
    assert len(stats) == 2
    lines = [json.loads(x) for x in (out / "logs.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2]
    for key in ("success_rate", "episode_return", "value_loss", "pred_loss", "explained_variance",
                "approx_kl", "clip_fraction", "entropy", "env_steps_per_s", "first_ratio_mean"):  # fmt: skip
        assert key in lines[-1], key
    # 2 envs x 3 decisions x 2 executed actions per iteration; a 5-step time limit ends episodes
    # mid-chunk, so the env steps are fewer (a held env does no work) and episodes end inside.
    assert 0 < lines[0]["env_steps"] <= 12 and lines[0]["episodes"] >= 2
    last = out / "checkpoints" / "last"
    for name in ("pretrained_model/config.json", "pretrained_model/model.safetensors",
                 "critic/model.safetensors", "critic/config.json", "adapter.safetensors",
                 "training_state/train_state.json",
                 "training_state/optimizers/policy/optimizer_state.safetensors",
                 "training_state/optimizers/critic/optimizer_state.safetensors"):  # fmt: skip
        assert (last / name).is_file(), name
    assert not [p for p in out.rglob("*") if p.suffix in (".pt", ".pth", ".pkl")]  # no pickles
    assert json.loads((last / "training_state/train_state.json").read_text())["iteration"] == 2


def test_first_ratio_is_one(run):
    _, stats, _, _ = run
    for s in stats:  # first minibatch of the first epoch: unchanged weights
        assert s["first_ratio_max_abs_dev"] < 1e-5, s["first_ratio_max_abs_dev"]
        assert abs(s["first_ratio_mean"] - 1) < 1e-6


def test_policy_checkpoint_reloads_with_lerobot(run):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_config
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    out, _, _, _ = run
    path = out / "checkpoints/last/pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    policy = make_policy(cfg, env_cfg=make_env_config("metaworld", task="metaworld-reach-v3"))
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    batch = pre({"observation.state": torch.zeros(1, 4), "observation.image": torch.rand(1, 3, 480, 480),
                 "task": ["reach"]})  # fmt: skip
    action = post(policy.select_action(batch))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    # The trained weights, not the initial ones.
    from safetensors.torch import load_file

    trained = load_file(str(path / "model.safetensors"))
    initial = load_file(str(run[2] / "model.safetensors"))
    assert any(not torch.equal(trained[k], initial[k]) for k in trained)
    log_std = load_file(str(out / "checkpoints/last/adapter.safetensors"))["log_std"]
    assert log_std.shape == (4,)


def test_critic_checkpoint_reloads_with_same_values(run):
    out, _, _, trained = run
    critic = T.load_onpolicy_critic(out / "checkpoints/last/critic").eval()
    trained.eval()
    assert critic.kind == "wcm" and critic.feature_dim == 4 and critic.history == 2  # the flattened state
    feats = torch.randn(3, 5, critic.feature_dim, generator=torch.Generator().manual_seed(0))
    first = torch.tensor([[True, False, False, True, False]] * 3)
    with torch.no_grad():
        torch.testing.assert_close(
            critic.values(feats, None, first), trained.values(feats, None, first), rtol=0, atol=0
        )
    stream_a, stream_b = critic.streaming(3), trained.streaming(3)
    for t in range(5):
        a, b = stream_a.step(feats[:, t], first[:, t]), stream_b.step(feats[:, t], first[:, t])
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_logging_and_cli_entry(tmp_path, caplog):
    from lerobot_wcm.cli import COMMANDS

    assert COMMANDS["train-onpolicy"][0] == "lerobot_wcm.rl.onpolicy.train"
    policy_path = _save_act(tmp_path / "act")
    with caplog.at_level(logging.INFO, logger=T.__name__):
        T.main([f"--policy.path={policy_path}", *ENV, "--critic.type=mlp", "--critic.hidden_sizes=[16]",
                "--num_envs=2", "--rollout_steps=2", "--iterations=1", "--update_epochs=1"])  # fmt: skip
    text = caplog.text
    for word in ("success", "value_loss", "ev", "kl", "clipfrac", "env steps/s"):
        assert word in text


# ------------------------------------------------------------------------------------------ refusals


def test_refuses_a_policy_with_no_log_prob(tmp_path):
    from lerobot.policies.factory import get_policy_class, make_policy_config

    cfg = make_policy_config(
        "vqbet", device="cpu", pretrained_backbone_weights=None, gpt_n_layer=1, gpt_hidden_dim=32,
        gpt_n_head=2,
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,)),
                        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )  # fmt: skip
    policy = get_policy_class("vqbet")(cfg)
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(cfg, dataset_stats=STATS)
    for x in (policy, pre, post):
        x.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="no stochastic head or log-prob"):
        T.main([f"--policy.path={tmp_path}", *ENV, "--iterations=1"])


def test_refuses_an_action_dim_mismatch(tmp_path):
    policy_path = _save_act(tmp_path / "act", action_dim=3)
    with pytest.raises(ValueError, match="action-dim mismatch.*4-D.*3-D"):
        T.main([f"--policy.path={policy_path}", *ENV, "--num_envs=1", "--iterations=1"])


def test_refuses_a_critic_with_other_features(tmp_path):
    critic = T.make_critic("mlp", 7, hidden_sizes=(8,))
    T.save_onpolicy_critic(critic, tmp_path / "critic", {"hidden_sizes": (8,)})
    policy_path = _save_act(tmp_path / "act")
    with pytest.raises(ValueError, match="features do not match the policy's"):
        T.main([f"--policy.path={policy_path}", *ENV, "--num_envs=1", "--iterations=1",
                f"--critic.path={tmp_path / 'critic'}"])  # fmt: skip


# ---------------------------------------------------- episode ends, sparse reward, held envs (toy env)


class _Toy(gym.Env):
    """Succeeds (and terminates) at its `succeed_at`-th step, or never; a shaped reward of 5 per step
    that the trainer must ignore. Counts the steps it really simulates."""

    metadata = {"render_fps": 10}
    steps_done = 0

    def __init__(self, succeed_at: int | None):
        self.succeed_at = succeed_at
        self.observation_space = spaces.Dict({
            "agent_pos": spaces.Box(-100, 100, (4,), np.float64),
            "environment_state": spaces.Box(-100, 100, (2,), np.float64),
        })  # fmt: skip
        self.action_space = spaces.Box(-1, 1, (4,), np.float32)
        self.task_description = "toy task"

    def _obs(self):
        t = float(self.t)
        return {"agent_pos": np.full(4, t), "environment_state": np.full(2, -t)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        assert np.isfinite(action).all(), "a held env was stepped"
        type(self).steps_done += 1
        self.t += 1
        success = self.succeed_at is not None and self.t >= self.succeed_at
        return self._obs(), 5.0, success, False, {"is_success": success}


@EnvConfig.register_subclass("wcm_test_toy")
@dataclass
class ToyEnvConfig(EnvConfig):
    task: str | None = "toy"
    succeed_at: int | None = 3
    features: dict = field(default_factory=lambda: {"action": PolicyFeature(FeatureType.ACTION, (4,))})

    @property
    def gym_kwargs(self) -> dict:
        return {}

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        fns = [lambda: _Toy(self.succeed_at) for _ in range(n_envs)]
        return {"toy": {0: gym.vector.SyncVectorEnv(fns)}}


@pytest.mark.parametrize("critic_type", ["wcm", "mlp"])
def test_success_ends_episodes_mid_chunk_with_a_sparse_reward(tmp_path, critic_type):
    # Success at step 3 with 2 executed actions per decision: each episode is 2 decisions, the second
    # cut after 1 action (the env is held, not stepped, for the rest of its chunk).
    policy_path = _save_act(tmp_path / "act", policy_type="weighted_act", image=False)
    cfg = T.TrainOnPolicyConfig(
        env=ToyEnvConfig(succeed_at=3), policy=T.PolicyFlags(path=str(policy_path)),
        critic=T.CriticFlags(type=critic_type, dim=16, n_heads=2, n_layers=1, hidden_sizes=[16]),
        num_envs=2, rollout_steps=4, iterations=2, update_epochs=1,
    )  # fmt: skip
    _Toy.steps_done = 0
    stats = T.train(cfg)
    for s in stats:
        assert s["episodes"] == 4 and s["success_rate"] == 1.0 and s["episode_return"] == 1.0
        assert s["env_steps"] - (stats[0]["env_steps"] if s is stats[1] else 0) == 12
        assert s["reward_mean"] == 0.5  # +1 once per episode, the shaped reward ignored
        # Not bit-exact: the update recomputes log-probs over other batch shapes, whose float32 sums
        # round differently on some CPUs (measured: 9.5e-7 here with torch 2.11); a wrong log-prob is far off.
        assert s["first_ratio_max_abs_dev"] < 1e-5, s["first_ratio_max_abs_dev"]
    assert _Toy.steps_done == 24


def test_wandb_logs_every_iteration_when_enabled(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    policy_path = _save_act(tmp_path / "act", image=False)
    out = tmp_path / "out"
    T.main([f"--policy.path={policy_path}", "--env.type=wcm_test_toy", "--critic.type=mlp",
            "--critic.hidden_sizes=[8]", "--num_envs=1", "--rollout_steps=2", "--iterations=2", "--update_epochs=1",
            f"--output_dir={out}", "--wandb.enable=true", "--wandb.mode=offline", "--wandb.project=wcm-test"])  # fmt: skip
    __import__("wandb").teardown()  # the wandb service writes the run file asynchronously; flush it
    runs = list((out / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1
    logged = [json.loads(x) for x in (out / "logs.jsonl").read_text().splitlines()]
    history = _wandb_history(runs[0])
    assert [h["train/iteration"] for h in history] == [1, 2]
    assert [h["_step"] for h in history] == [x["env_steps"] for x in logged]  # logged at the env-step count
    assert [h["train/success_rate"] for h in history] == [x["success_rate"] for x in logged]


def _wandb_history(path: Path) -> list[dict]:
    """The history rows of an offline wandb run file (its records are protobufs)."""
    from wandb.proto import wandb_internal_pb2
    from wandb.sdk.internal import datastore

    store = datastore.DataStore()
    store.open_for_scan(str(path))
    rows = []
    while (data := store.scan_data()) is not None:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(data)
        if record.WhichOneof("record_type") == "history":
            row = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            rows.append({**row, "_step": record.history.step.num})
    return rows


def test_time_limit_truncates_mid_chunk_and_bootstraps(tmp_path):
    policy_path = _save_act(tmp_path / "act", image=False)
    cfg = T.TrainOnPolicyConfig(
        env=ToyEnvConfig(succeed_at=None), policy=T.PolicyFlags(path=str(policy_path)),
        critic=T.CriticFlags(type="wcm", dim=16, n_heads=2, n_layers=1),
        num_envs=2, rollout_steps=4, iterations=1, update_epochs=1, max_episode_steps=3,
    )  # fmt: skip
    _Toy.steps_done = 0
    (s,) = T.train(cfg)
    assert s["episodes"] == 4 and s["success_rate"] == 0.0 and s["reward_mean"] == 0.0
    assert s["env_steps"] == 12 == _Toy.steps_done


def test_async_vector_env(tmp_path):
    policy_path = _save_act(tmp_path / "act", image=False)
    cfg = T.TrainOnPolicyConfig(
        env=ToyEnvConfig(succeed_at=3), policy=T.PolicyFlags(path=str(policy_path)),
        critic=T.CriticFlags(type="wcm", dim=16, n_heads=2, n_layers=1),
        num_envs=2, rollout_steps=4, iterations=1, update_epochs=1, use_async_envs=True,
    )  # fmt: skip
    (s,) = T.train(cfg)
    assert s["episodes"] == 4 and s["success_rate"] == 1.0 and s["env_steps"] == 12


# ------------------------------------------------------------------ Flow-SDE: tiny π0 / π0.5 end to end


def _save_tiny_pi(path: Path, policy_type: str, tokenizer: Path, input_features: dict, action_dim: int):
    """`tiny_models.save_tiny_pi_vla` for other features (here MetaWorld's: `observation.image` 480 px,
    4-d state and action); build and load it under the `tiny_pi` fixture."""
    import importlib
    from unittest import mock

    from lerobot.policies.pi0 import PI0Config, PI0Policy, make_pi0_pre_post_processors
    from lerobot.policies.pi05 import PI05Config, PI05Policy, make_pi05_pre_post_processors
    from lerobot.processor import TokenizerProcessorStep
    from tiny_models import TINY_PI_FLAGS

    config_cls, policy_cls, make_processors = {
        "pi0": (PI0Config, PI0Policy, make_pi0_pre_post_processors),
        "pi05": (PI05Config, PI05Policy, make_pi05_pre_post_processors),
    }[policy_type]
    # n_action_steps 2 of a 4-step chunk: the env executes part of each chunk.
    config = config_cls(
        **{**TINY_PI_FLAGS, "n_action_steps": 2}, input_features=input_features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )  # fmt: skip
    torch.manual_seed(0)
    policy_cls(config).save_pretrained(path)
    stats = {}
    for key, ft in {**input_features, "action": PolicyFeature(FeatureType.ACTION, (action_dim,))}.items():
        if ft.type is not FeatureType.VISUAL:
            d = ft.shape[0]
            stats[key] = {"mean": torch.zeros(d), "std": torch.ones(d), "min": -torch.ones(d),
                          "max": torch.ones(d), "q01": -torch.ones(d), "q99": torch.ones(d)}  # fmt: skip

    def local_tokenizer(**kw):
        return TokenizerProcessorStep(**{**kw, "tokenizer_name": str(tokenizer)})

    module = importlib.import_module(make_processors.__module__)
    with mock.patch.object(module, "TokenizerProcessorStep", local_tokenizer):
        pre, post = make_processors(config, stats)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


MW_PI_FEATURES = {
    "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 480, 480)),
    "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
}


@pytest.mark.parametrize("policy_type", ["pi0", "pi05"])
def test_flow_sde_pi_end_to_end_on_metaworld(tmp_path, tiny_pi, tokenizer, policy_type):
    """A tiny π runs 2 PPO iterations of Flow-SDE on LeRobot's MetaWorld env; its policy checkpoint
    reloads with LeRobot and its critic with load_onpolicy_critic."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_config
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from safetensors.torch import load_file

    policy_path = _save_tiny_pi(tmp_path / policy_type, policy_type, tokenizer, MW_PI_FEATURES, 4)
    out = tmp_path / "out"
    argv = [
        f"--policy.path={policy_path}", *ENV, "--critic.type=wcm", "--critic.dim=16", "--critic.n_heads=2",
        "--critic.n_layers=1", "--critic.history=2", "--num_envs=2", "--rollout_steps=2", "--iterations=2",
        "--update_epochs=1", "--num_minibatches=2", "--max_episode_steps=3", f"--output_dir={out}",
    ]  # fmt: skip
    cfg = __import__("draccus").parse(T.TrainOnPolicyConfig, args=argv)
    stats, adapter, critic = T.train(cfg, return_models=True)
    assert len(stats) == 2
    for s in stats:
        assert s["first_ratio_max_abs_dev"] == 0.0 and s["first_ratio_mean"] == 1.0, s  # exactly 1
        assert math.isfinite(s["value_loss"]) and math.isfinite(s["approx_kl"])
    assert stats[0]["env_steps"] > 0 and stats[0]["episodes"] >= 2  # 3-step limit, 2 actions a decision

    path = out / "checkpoints/last/pretrained_model"
    pcfg = PreTrainedConfig.from_pretrained(path)
    assert pcfg.type == policy_type
    pcfg.pretrained_path = path
    policy = make_policy(pcfg, env_cfg=make_env_config("metaworld", task="metaworld-reach-v3"))
    pre, post = make_pre_post_processors(pcfg, pretrained_path=str(path))
    batch = pre({"observation.state": torch.zeros(1, 4), "observation.image": torch.rand(1, 3, 480, 480),
                 "task": ["reach"]})  # fmt: skip
    action = post(policy.select_action(batch))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    trained = load_file(str(path / "model.safetensors"))
    initial = load_file(str(policy_path / "model.safetensors"))
    assert trained.keys() == initial.keys()
    assert any(not torch.equal(trained[k], initial[k]) for k in trained)  # the trained weights
    loaded = policy.state_dict()
    for k, v in adapter.policy.state_dict().items():
        torch.testing.assert_close(loaded[k], v, rtol=0, atol=0)

    reloaded = T.load_onpolicy_critic(out / "checkpoints/last/critic").eval()
    critic.eval()
    assert reloaded.feature_dim == adapter.feature_dim  # the VLM prefix width
    feats = torch.randn(2, 4, reloaded.feature_dim, generator=torch.Generator().manual_seed(0))
    first = torch.tensor([[True, False, True, False]] * 2)
    with torch.no_grad():
        torch.testing.assert_close(reloaded.values(feats, None, first), critic.values(feats, None, first),
                                   rtol=0, atol=0)  # fmt: skip


# ------------------------------------------------------------------------------------------- resume


def _toy_cfg(policy_path: Path, out: Path, iterations: int, **kw) -> T.TrainOnPolicyConfig:
    return T.TrainOnPolicyConfig(
        env=ToyEnvConfig(succeed_at=3), policy=T.PolicyFlags(path=str(policy_path)),
        critic=T.CriticFlags(type="wcm", dim=16, n_heads=2, n_layers=1, history=2),
        num_envs=2, rollout_steps=3, iterations=iterations, update_epochs=1, output_dir=out, save_freq=1,
        **kw,
    )  # fmt: skip


def test_resume_continues_from_the_last_checkpoint(tmp_path, monkeypatch):
    from lerobot.optim.optimizers import load_optimizer_state_dict
    from safetensors.torch import load_file

    policy_path = _save_act(tmp_path / "act", image=False)
    out = tmp_path / "out"
    first = T.train(_toy_cfg(policy_path, out, 2))
    ckpt = out / "checkpoints" / "000002"  # checkpoints/last as it was after iteration 2
    assert json.loads((ckpt / "training_state/train_state.json").read_text())["iteration"] == 2

    seen = {}
    real_train, real_load_critic = T._train, T.load_onpolicy_critic

    def spy_train(cfg, policy, pre, post, adapter, *args):  # the weights the resumed run starts from
        seen["policy"] = {k: v.clone() for k, v in adapter.policy.state_dict().items()}
        seen["log_std"] = adapter.log_std.detach().clone()
        return real_train(cfg, policy, pre, post, adapter, *args)

    def spy_critic(path, *args):
        seen["critic_path"] = Path(path)
        seen["critic"] = critic = real_load_critic(path, *args)
        seen["critic_state"] = {k: v.clone() for k, v in critic.state_dict().items()}
        return critic

    monkeypatch.setattr(T, "_train", spy_train)
    monkeypatch.setattr(T, "load_onpolicy_critic", spy_critic)
    # --policy.path is not needed on resume: the policy comes from the checkpoint.
    cfg = _toy_cfg(policy_path, out, 3, resume=True)
    cfg.policy.path = None
    (third,) = T.train(cfg)

    assert third["iteration"] == 3
    lines = [json.loads(x) for x in (out / "logs.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2, 3]
    assert lines[:2] == first
    # The count continues; the envs start new episodes, so iteration 3 steps as much as iteration 1.
    assert third["env_steps"] == first[1]["env_steps"] + first[0]["env_steps"]
    state = json.loads((out / "checkpoints/last/training_state/train_state.json").read_text())
    assert state["iteration"] == 3 and state["env_steps"] == third["env_steps"]
    # Policy weights, log_std and the critic start from the iteration-2 checkpoint, not from --policy.path.
    saved = load_file(str(ckpt / "pretrained_model/model.safetensors"))
    initial = load_file(str(policy_path / "model.safetensors"))
    assert any(not torch.equal(saved[k], initial[k]) for k in saved)
    for k, v in saved.items():
        torch.testing.assert_close(seen["policy"][k], v, rtol=0, atol=0)
    torch.testing.assert_close(seen["log_std"], load_file(str(ckpt / "adapter.safetensors"))["log_std"])
    assert seen["critic_path"].parent.name == "last" and seen["critic_path"].name == "critic"
    for k, v in load_file(str(ckpt / "critic/model.safetensors")).items():
        torch.testing.assert_close(seen["critic_state"][k], v, rtol=0, atol=0)
    # Both optimisers continue: one step per iteration here, so AdamW's step count reaches 3, not 1.
    for name in ("policy", "critic"):
        before = load_optimizer_state_dict(ckpt / "training_state/optimizers" / name)["state"]
        after = load_optimizer_state_dict(out / "checkpoints/last/training_state/optimizers" / name)["state"]
        assert {float(s["step"]) for s in before.values()} == {2.0}
        assert {float(s["step"]) for s in after.values()} == {3.0}


def test_resume_without_a_checkpoint_is_refused(tmp_path):
    policy_path = _save_act(tmp_path / "act", image=False)
    with pytest.raises(ValueError, match="--resume=true but .* holds no checkpoint to resume from"):
        T.train(_toy_cfg(policy_path, tmp_path / "empty", 1, resume=True))
    with pytest.raises(ValueError, match="--resume=true needs --output_dir"):
        T.train(_toy_cfg(policy_path, None, 1, resume=True))
    # A fresh run never writes into an earlier run's folder.
    (tmp_path / "earlier").mkdir()
    (tmp_path / "earlier" / "logs.jsonl").write_text("{}\n")
    with pytest.raises(FileExistsError, match="already holds a run; continue it with --resume=true"):
        T.train(_toy_cfg(policy_path, tmp_path / "earlier", 1))
    assert (tmp_path / "earlier" / "logs.jsonl").read_text() == "{}\n"


# ----------------------------------------------------------------- accelerate launch: 2 CPU processes (gloo)

# Each rank's entry point: registers the toy env (by importing this module), records the weights it ends
# with, then runs the CLI as `accelerate launch -m lerobot_wcm.cli train-onpolicy ...` would.
_LAUNCHER = '''
import hashlib, json, os, sys
from pathlib import Path

import test_onpolicy_train  # noqa: F401  (registers --env.type=wcm_test_toy)
from lerobot_wcm.rl.onpolicy import train as T

real_train = T._train


def spy_train(*args):
    stats, critic = real_train(*args)
    state = {**{"adapter." + k: v for k, v in args[4].state_dict().items()},
             **{"critic." + k: v for k, v in critic.state_dict().items()}}
    hashes = {k: hashlib.sha256(v.detach().cpu().contiguous().numpy().tobytes()).hexdigest()
              for k, v in state.items()}
    dump = Path(os.environ["WCM_TEST_DUMP"]) / f"rank{os.environ['RANK']}.json"
    dump.write_text(json.dumps({"hashes": hashes, "stats": stats}))
    return stats, critic


T._train = spy_train
from lerobot_wcm.cli import main

main(sys.argv[1:])
'''


def _sha(t: torch.Tensor) -> str:
    import hashlib

    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()


def test_accelerate_launch_two_cpu_processes(tmp_path):
    import socket
    import subprocess
    import sys

    from safetensors.torch import load_file

    policy_path = _save_act(tmp_path / "act", policy_type="weighted_act", image=False)
    out, dumps = tmp_path / "out", tmp_path / "dumps"
    dumps.mkdir()
    launcher = tmp_path / "launch.py"
    launcher.write_text(_LAUNCHER)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # `--multi_gpu` starts the ranks through torchrun; `--device=cpu` makes their Accelerator use gloo
    # (accelerate's own `--cpu` flag would start one process only).
    cmd = [
        str(Path(sys.executable).parent / "accelerate"), "launch", "--multi_gpu", "--num_processes=2",
        "--num_machines=1", "--mixed_precision=no", "--dynamo_backend=no", f"--main_process_port={port}",
        str(launcher), "train-onpolicy", "--env.type=wcm_test_toy", "--env.succeed_at=3",
        f"--policy.path={policy_path}", "--device=cpu", "--critic.type=wcm", "--critic.dim=16",
        "--critic.n_heads=2", "--critic.n_layers=1", "--num_envs=2", "--rollout_steps=4", "--iterations=2",
        "--update_epochs=1", f"--output_dir={out}",
    ]  # fmt: skip
    pythonpath = os.pathsep.join(p for p in (str(Path(__file__).parent), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "WCM_TEST_DUMP": str(dumps), "PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]

    rank0, rank1 = (json.loads((dumps / f"rank{r}.json").read_text()) for r in (0, 1))
    # The gradients were averaged: both ranks end with the same policy, log_std and critic, bit for bit.
    assert rank0["hashes"] == rank1["hashes"]
    # Stats over both ranks' envs (2 ranks x 2 envs, each 2 episodes of 3 env steps per iteration), the
    # same on every rank; only the main process wrote logs and one checkpoint.
    assert rank0["stats"] == rank1["stats"]
    lines = [json.loads(x) for x in (out / "logs.jsonl").read_text().splitlines()]
    assert [x["iteration"] for x in lines] == [1, 2]
    assert [x["episodes"] for x in lines] == [8, 8] and [x["env_steps"] for x in lines] == [24, 48]
    assert all(x["success_rate"] == 1.0 for x in lines)
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["last"]
    # The checkpoint holds those weights, and training changed them.
    last = out / "checkpoints" / "last"
    trained = load_file(str(last / "pretrained_model" / "model.safetensors"))
    initial = load_file(str(policy_path / "model.safetensors"))
    assert any(not torch.equal(trained[k], initial[k]) for k in trained)
    for k, v in trained.items():
        assert _sha(v) == rank1["hashes"][f"adapter.policy.{k}"], k
    assert _sha(load_file(str(last / "adapter.safetensors"))["log_std"]) == rank1["hashes"]["adapter.log_std"]
    for k, v in load_file(str(last / "critic" / "model.safetensors")).items():
        assert _sha(v) == rank1["hashes"][f"critic.{k}"], k
