"""`lerobot-wcm train-onpolicy`: PPO (Gaussian ACT, Flow-SDE π0 / π0.5) with a WCM or MLP critic on
LeRobot's simulation envs.

    lerobot-wcm train-onpolicy --policy.path=PATH --env.type=metaworld --env.task=metaworld-reach-v3 \\
        --critic.type=wcm --num_envs=8 --rollout_steps=20 --iterations=100 --output_dir=outputs/ppo

**Envs** come from ``lerobot.envs.factory.make_env`` (any ``--env.type``). The trainer takes the env
factories of the vector env it returns and rebuilds it (Sync, or Async with ``--use_async_envs``)
with ``AutoresetMode.SAME_STEP``, so that a truncated episode's real final observation arrives in
``infos["final_obs"]`` for bootstrapping. It does not use the eval path's ``FreezeAfterEpisodeEnd``
(lerobot's ``_LazyAsyncVectorEnv`` adds it): each sub-env is wrapped in :class:`ChunkGate` instead,
which holds an env whose episode ended mid-chunk (NaN action rows) until the next decision, and
optionally in gymnasium's ``TimeLimit`` (``--max_episode_steps``). Observations go through what
``lerobot-eval`` runs: ``preprocess_observation``, the task string (``task_description``), the env
preprocessor (``make_env_pre_post_processors``), then the policy's preprocessor; action chunks go
through the policy's postprocessor and the env postprocessor.

**Reward** is sparse: +1 at the first success of an episode (``info["is_success"]``, or
``final_info`` at an episode end), 0 otherwise; the env's own (shaped) reward is not used.

**One PPO step is one decision**: the policy samples a chunk, the env executes its first
``executed_steps`` actions (stopping that env's chunk at an episode end), and the rewards are summed.
GAE (γ, λ) per decision, then ``update_epochs`` × minibatches (over envs) of the clipped /
dual-clipped policy loss and the critic's loss (clipped Huber + WCM's prediction loss), each with its
own AdamW and grad clipping.

**Critic features**: the adapter's (π's VLM prefix mean). ACT gives none, so the critic then reads the
flattened preprocessed (normalised) ``observation.state`` and ``observation.environment_state`` of the
decision (``--critic.features=state``); a policy with neither is refused.

**Outputs** under ``output_dir/checkpoints/last/`` (and ``checkpoints/<iteration>/``):
``pretrained_model/`` (``policy.save_pretrained`` + its processors: ``--policy.path`` and
``lerobot-eval`` load it), ``critic/`` (``model.safetensors`` + ``config.json``, loaded by
:func:`load_onpolicy_critic`), ``adapter.safetensors`` (the Gaussian ``log_std``) and
``training_state/`` (``train_state.json`` with the iteration, optimiser states). Logs: Python logging,
tqdm, and ``output_dir/logs.jsonl`` (one line of stats per iteration). ``--resume=true`` (same
``--output_dir``) reloads all of ``checkpoints/last`` and continues the iteration and env-step counts
up to ``--iterations``; the envs start new episodes and the critic's window history starts empty.

**Several processes**: ``accelerate launch --multi_gpu --num_processes=N -m lerobot_wcm.cli
train-onpolicy ...`` (with ``--device=cpu``, or on a host without GPUs, the ranks use gloo; accelerate's
own ``--cpu`` flag starts one process only). Each rank builds its own ``num_envs`` envs, seeded by rank,
and samples with its own generator; the adapter's and the critic's gradients are averaged across ranks
(one all-reduce per minibatch, through ``accelerate.Accelerator.reduce``) before clipping, so every rank
takes the same step; advantages are normalised per rank. Stats are summed (episodes, env steps,
successes) or averaged (losses) across ranks; only the main process logs and writes checkpoints. A
single process (no ``WORLD_SIZE`` > 1) creates no Accelerator and runs exactly as before.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.default import WandBConfig
from lerobot.envs.configs import EnvConfig
from torch import Tensor

import lerobot_wcm.envs.metaworld  # noqa: F401  (registers --env.type=metaworld_wcm)
from lerobot_wcm.envs.vector import Pipeline, make_vector_env, stack_obs, step_successes, task_strings
from lerobot_wcm.rl.onpolicy import ppo
from lerobot_wcm.rl.onpolicy.critics import CRITIC_TYPES, OnPolicyCritic, make_critic
from lerobot_wcm.rl.onpolicy.gae import gae
from lerobot_wcm.rl.onpolicy.policies import PolicyAdapter, RolloutSample, make_adapter

logger = logging.getLogger(__name__)

ACTION = "action"
STATE_KEYS = ("observation.state", "observation.environment_state")
CRITIC_WEIGHTS, CRITIC_CONFIG = "model.safetensors", "config.json"
RANK_SEED_STRIDE = 1_000_003  # rank r's envs and sampling generator are seeded cfg.seed + r * stride


@dataclass
class PolicyFlags:
    # A LeRobot policy checkpoint (pretrained_model dir or a lerobot-train output dir).
    path: str | None = None
    lr: float = 1e-5
    # Actions of each chunk the env executes (default: the policy's n_action_steps).
    executed_steps: int | None = None
    # Gaussian (ACT) adapters: the initial std in normalised action units.
    init_std: float = 0.5
    # Flow-SDE (π0 / π0.5) adapters: noise level and denoising steps (default the policy's).
    noise_level: float = 0.5
    num_steps: int | None = None


@dataclass
class CriticFlags:
    type: str = "wcm"
    # A critic checkpoint this trainer wrote (checkpoints/last/critic) to start from.
    path: str | None = None
    lr: float = 1e-4
    # "auto": the adapter's features, else the decision's state ("state").
    features: str = "auto"
    # wcm: decisions per window (K), model size, prediction loss weight (0: the λ=0 ablation).
    history: int = 3
    dim: int = 128
    n_heads: int = 4
    n_layers: int = 2
    lambda_pred: float = 0.4
    # mlp: hidden sizes (RLinf's value head).
    hidden_sizes: list[int] = field(default_factory=lambda: [512, 128])


@dataclass
class TrainOnPolicyConfig:
    env: EnvConfig | None = None  # a draccus choice: --env.type=metaworld|pusht|libero|...
    policy: PolicyFlags = field(default_factory=PolicyFlags)
    critic: CriticFlags = field(default_factory=CriticFlags)
    output_dir: Path | None = None
    num_envs: int = 8
    use_async_envs: bool = False
    # An extra time limit per episode in env steps (gymnasium TimeLimit); None keeps the env's own.
    max_episode_steps: int | None = None
    iterations: int = 100
    # Decisions per env per iteration.
    rollout_steps: int = 20
    update_epochs: int = 4
    # Minibatches per epoch, split over envs (each minibatch: all decisions of num_envs/num_minibatches envs).
    num_minibatches: int = 1
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    dual_clip: float | None = 3.0
    value_clip: float | None = 0.2
    huber_delta: float = 10.0
    grad_clip: float = 1.0
    entropy_coef: float = 0.0
    seed: int = 0
    device: str | None = None
    # Save checkpoints/<iteration> every save_freq iterations (checkpoints/last always); 0: last only.
    save_freq: int = 0
    # Continue from output_dir/checkpoints/last (policy, log_std, critic, optimizers, iteration) up to
    # --iterations; the envs start new episodes.
    resume: bool = False
    # lerobot-train's --wandb.* flags (enable, project, entity, notes, run_id, mode).
    wandb: WandBConfig = field(default_factory=WandBConfig)


def resume_checkpoint(cfg: TrainOnPolicyConfig) -> Path | None:
    """``output_dir/checkpoints/last`` for ``--resume=true`` (refused without one); None otherwise.
    A fresh run refuses an output_dir that already holds files, as lerobot-train does."""
    if not cfg.resume:
        out = None if cfg.output_dir is None else Path(cfg.output_dir)
        if out is not None and out.is_dir() and any(out.iterdir()):
            raise FileExistsError(
                f"--output_dir={cfg.output_dir} already holds a run; continue it with --resume=true, "
                "or choose another --output_dir"
            )
        return None
    if cfg.output_dir is None:
        raise ValueError("--resume=true needs --output_dir (the run to continue)")
    last = Path(cfg.output_dir) / "checkpoints" / "last"
    needed = ("pretrained_model/config.json", "critic/config.json", "training_state/train_state.json",
              "training_state/optimizers/policy", "training_state/optimizers/critic")  # fmt: skip
    missing = [name for name in needed if not (last / name).exists()]
    if missing:
        raise ValueError(
            f"--resume=true but {last} holds no checkpoint to resume from (missing {', '.join(missing)}): "
            "run without --resume first, or point --output_dir at an earlier run"
        )
    return last


def validate(cfg: TrainOnPolicyConfig) -> None:
    if cfg.env is None:
        raise ValueError("--env.type is required (e.g. --env.type=metaworld --env.task=metaworld-reach-v3)")
    if not cfg.policy.path and not cfg.resume:
        raise ValueError("--policy.path is required (a LeRobot policy checkpoint)")
    if cfg.critic.type not in CRITIC_TYPES:
        raise ValueError(f"--critic.type must be one of {CRITIC_TYPES}, got {cfg.critic.type!r}")
    if cfg.critic.features not in ("auto", "state"):
        raise ValueError(f"--critic.features must be 'auto' or 'state', got {cfg.critic.features!r}")
    for name in ("num_envs", "iterations", "rollout_steps", "update_epochs", "num_minibatches"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.num_minibatches > cfg.num_envs:
        raise ValueError(
            f"--num_minibatches={cfg.num_minibatches} > --num_envs={cfg.num_envs}: minibatches split envs"
        )


# ----------------------------------------------------------------------------------------- batches


def _select(batch: dict[str, Any], idx: Tensor) -> dict[str, Any]:
    out = {}
    for k, v in batch.items():
        if isinstance(v, Tensor) and v.dim() > 0:
            out[k] = v[idx.to(v.device)]
        elif isinstance(v, list | tuple):
            out[k] = [v[i] for i in idx.tolist()]
        else:
            out[k] = v
    return out


def _cat(batches: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for k, v in batches[0].items():
        if isinstance(v, Tensor) and v.dim() > 0:
            out[k] = torch.cat([b[k] for b in batches])
        elif isinstance(v, list | tuple):
            out[k] = [x for b in batches for x in b[k]]
        else:
            out[k] = v
    return out


def state_features(batch: dict[str, Any]) -> Tensor:
    """[B, F]: the flattened preprocessed observation.state (+ environment_state) of a batch."""
    parts = [batch[k].flatten(1).float() for k in STATE_KEYS if isinstance(batch.get(k), Tensor)]
    if not parts:
        raise ValueError(
            "The policy gives no critic features and its batch holds no observation.state or "
            "observation.environment_state for the critic to read."
        )
    return torch.cat(parts, dim=-1)


# ------------------------------------------------------------------------------------------ critic


def critic_kwargs(flags: CriticFlags) -> dict[str, Any]:
    if flags.type == "mlp":
        return {"hidden_sizes": tuple(flags.hidden_sizes)}
    return {
        "history": flags.history,
        "dim": flags.dim,
        "n_heads": flags.n_heads,
        "n_layers": flags.n_layers,
        "lambda_pred": flags.lambda_pred,
    }


def save_onpolicy_critic(critic: OnPolicyCritic, directory: Path, kwargs: dict[str, Any]) -> None:
    from safetensors.torch import save_file

    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in critic.state_dict().items()}
    save_file(state, str(directory / CRITIC_WEIGHTS))
    meta = {"type": critic.kind, "feature_dim": critic.feature_dim, "action_dim": critic.action_dim,
            "kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in kwargs.items()}}  # fmt: skip
    (directory / CRITIC_CONFIG).write_text(json.dumps(meta, indent=2))


def load_onpolicy_critic(directory: str | Path, device: str = "cpu") -> OnPolicyCritic:
    """A critic :func:`save_onpolicy_critic` wrote (``checkpoints/last/critic``)."""
    from safetensors.torch import load_file

    directory = Path(directory)
    meta = json.loads((directory / CRITIC_CONFIG).read_text())
    kwargs = dict(meta["kwargs"])
    if "hidden_sizes" in kwargs:
        kwargs["hidden_sizes"] = tuple(kwargs["hidden_sizes"])
    critic = make_critic(meta["type"], meta["feature_dim"], meta["action_dim"], **kwargs)
    critic.load_state_dict(load_file(str(directory / CRITIC_WEIGHTS)))
    return critic.to(device)


def _window_value(critic: OnPolicyCritic, history: list[Tensor], feat: Tensor) -> Tensor:
    """V of one env's window: its decisions of this episode so far (oldest first) and ``feat``."""
    frames = [*history, feat][-critic.history :]
    pad = critic.history - len(frames)
    x = torch.stack([torch.zeros_like(feat)] * pad + frames)[None]
    valid = torch.tensor([[False] * pad + [True] * len(frames)], device=feat.device)
    with torch.inference_mode():
        return critic.values(x, valid)[0, -1]


# ------------------------------------------------------------------------------------------- ranks


class Ranks:
    """The processes of an ``accelerate launch`` run (one ``Accelerator``), or a single process
    (``accelerator`` None, or one process): then every method is a no-op."""

    def __init__(self, accelerator: Any = None):
        self.acc = accelerator if accelerator is not None and accelerator.num_processes > 1 else None
        self.rank = 0 if self.acc is None else self.acc.process_index
        self.world = 1 if self.acc is None else self.acc.num_processes
        self.is_main = self.acc is None or self.acc.is_main_process

    def barrier(self) -> None:
        if self.acc is not None:
            self.acc.wait_for_everyone()

    def broadcast_params(self, params: list[Tensor]) -> None:
        """Rank 0's values of ``params`` on every rank (they start identical; this makes it certain)."""
        if self.acc is not None:
            with torch.no_grad():
                for p in params:
                    torch.distributed.broadcast(p.data, src=0)

    def average_grads(self, params: list[Tensor]) -> None:
        """Replaces each ``.grad`` with its mean over ranks (one flat all-reduce)."""
        if self.acc is None:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        flat = self.acc.reduce(torch.cat([g.reshape(-1) for g in grads]), reduction="mean")
        for g, v in zip(grads, flat.split([g.numel() for g in grads]), strict=True):
            g.copy_(v.view_as(g))

    def reduce(self, values: list[float], reduction: str, device: Any) -> list[float]:
        if self.acc is None:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=device)
        return self.acc.reduce(t, reduction=reduction).tolist()


def make_ranks(cfg: TrainOnPolicyConfig, accelerator: Any = None) -> Ranks:
    """An Accelerator under ``accelerate launch`` (``WORLD_SIZE`` > 1), as lerobot-train makes it."""
    if accelerator is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        from accelerate import Accelerator

        accelerator = Accelerator(cpu=cfg.device == "cpu")
    return Ranks(accelerator)


# ------------------------------------------------------------------------------------------- train


def _save(cfg, out: Path, tag: str, policy, pre, post, adapter, critic, ckw, opts, iteration, env_steps):
    from safetensors.torch import save_file

    root = out / "checkpoints" / tag
    model_dir = root / "pretrained_model"
    policy.save_pretrained(model_dir)
    pre.save_pretrained(model_dir)
    post.save_pretrained(model_dir)
    save_onpolicy_critic(critic, root / "critic", ckw)
    extra = {
        k: v.detach().cpu().contiguous()
        for k, v in adapter.named_parameters()
        if not k.startswith("policy.")
    }
    if extra:
        save_file(extra, str(root / "adapter.safetensors"))
    state_dir = root / "training_state"
    state_dir.mkdir(parents=True, exist_ok=True)
    # LeRobot's own optimizer-state format (safetensors + JSON), never a pickle.
    from lerobot.optim.optimizers import save_optimizer_state

    save_optimizer_state(opts, state_dir / "optimizers")
    (state_dir / "train_state.json").write_text(
        json.dumps({"iteration": iteration, "env_steps": env_steps, "seed": cfg.seed}, indent=2)
    )


def train(cfg: TrainOnPolicyConfig, return_models: bool = False, accelerator: Any = None) -> Any:
    """Run PPO; returns the per-iteration stats (also logged and written to logs.jsonl), and with
    ``return_models`` ``(stats, adapter, critic)``. Under ``accelerate launch`` (or with an
    ``accelerator`` of several processes) each rank runs this with its own envs."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless MuJoCo envs; must precede the first mujoco import
    from lerobot.envs.factory import make_env_pre_post_processors
    from tqdm import tqdm

    from lerobot_wcm.rl.rollouts import load_policy

    validate(cfg)
    ranks = make_ranks(cfg, accelerator)
    resume_dir = resume_checkpoint(cfg)
    ranks.barrier()  # every rank checked output_dir before the main process writes into it
    torch.manual_seed(cfg.seed)
    policy_path = str(resume_dir / "pretrained_model") if resume_dir is not None else cfg.policy.path
    device_name = cfg.device if cfg.device or ranks.acc is None else str(ranks.acc.device)
    policy, pre, post = load_policy(policy_path, device_name)
    device = next(policy.parameters()).device
    adapter_kw: dict[str, Any] = {"executed_steps": cfg.policy.executed_steps}
    from lerobot.policies.act.configuration_act import ACTConfig

    if isinstance(policy.config, ACTConfig):
        adapter_kw["init_std"] = cfg.policy.init_std
    else:
        adapter_kw.update(noise_level=cfg.policy.noise_level, num_steps=cfg.policy.num_steps)
    adapter: PolicyAdapter = make_adapter(policy, **adapter_kw)  # refuses policies with no log-prob
    if resume_dir is not None and (resume_dir / "adapter.safetensors").is_file():
        from safetensors.torch import load_file

        params = dict(adapter.named_parameters())
        with torch.no_grad():
            for name, value in load_file(str(resume_dir / "adapter.safetensors")).items():
                params[name].copy_(value)

    env_pre, env_post = make_env_pre_post_processors(cfg.env, policy.config)
    vec = make_vector_env(cfg.env, cfg.num_envs, cfg.use_async_envs, cfg.max_episode_steps)
    try:
        stats, critic = _train(
            cfg, policy, pre, post, adapter, env_pre, env_post, vec, device, tqdm, resume_dir, ranks
        )
        return (stats, adapter, critic) if return_models else stats
    finally:
        vec.close()


def _train(
    cfg, policy, pre, post, adapter, env_pre, env_post, vec, device, tqdm, resume_dir=None, ranks=None
):
    ranks = ranks if ranks is not None else Ranks()
    n, steps = cfg.num_envs, cfg.rollout_steps
    start, env_steps = 0, 0
    if resume_dir is not None:
        state = json.loads((resume_dir / "training_state" / "train_state.json").read_text())
        start, env_steps = int(state["iteration"]), int(state["env_steps"])
        logger.info("Resuming from %s at iteration %d (%d env steps)", resume_dir, start, env_steps)
    env_dim = int(np.prod(vec.single_action_space.shape))
    if env_dim != adapter.action_dim:
        raise ValueError(
            f"env/policy action-dim mismatch: the env {cfg.env.type!r} takes {env_dim}-D actions but the "
            f"policy outputs {adapter.action_dim}-D actions (its output_features['action'])."
        )
    pipe = Pipeline(pre, post, env_pre, env_post, task_strings(vec, n))
    rank_seed = cfg.seed + start + ranks.rank * RANK_SEED_STRIDE
    gen = torch.Generator(device=device).manual_seed(rank_seed)
    obs, _ = vec.reset(seed=rank_seed)

    use_adapter = cfg.critic.features == "auto" and adapter.feature_dim is not None

    def features_of(batch, sample: RolloutSample | None = None) -> Tensor:
        if use_adapter:
            if sample is not None and sample.features is not None:
                return sample.features.float()
            return adapter.features(batch).float()
        return state_features(batch)

    first_batch = pipe.batch(obs)
    feature_dim = int(features_of(first_batch).shape[-1])
    exec_steps = adapter.executed_steps
    pred_dim = exec_steps * adapter.action_dim
    ckw = critic_kwargs(cfg.critic)
    critic_path = str(resume_dir / "critic") if resume_dir is not None else cfg.critic.path
    if critic_path:
        critic = load_onpolicy_critic(critic_path, str(device))
        if critic.feature_dim != feature_dim:
            raise ValueError(
                f"The critic at {critic_path} reads {critic.feature_dim}-D features, but this policy's "
                f"critic features are {feature_dim}-D: a critic whose features do not match the policy's."
            )
        if critic.action_dim is not None and critic.action_dim != pred_dim:
            raise ValueError(
                f"The critic at {critic_path} reads {critic.action_dim}-D executed chunks, but this "
                f"policy executes {exec_steps} x {adapter.action_dim} = {pred_dim}."
            )
    else:
        critic = make_critic(cfg.critic.type, feature_dim, pred_dim, **ckw).to(device)
    ckw = critic_kwargs(cfg.critic) if not critic_path else json.loads(
        (Path(critic_path) / CRITIC_CONFIG).read_text())["kwargs"]  # fmt: skip
    k = critic.history
    stream = critic.streaming(n)
    pol_params = [p for p in adapter.parameters() if p.requires_grad]
    critic_params = list(critic.parameters())
    ranks.broadcast_params(pol_params + critic_params)
    opt_pol = torch.optim.AdamW(pol_params, lr=cfg.policy.lr)
    opt_critic = torch.optim.AdamW(critic_params, lr=cfg.critic.lr)
    if resume_dir is not None:
        from lerobot.optim.optimizers import load_optimizer_state

        opt_dir = resume_dir / "training_state" / "optimizers"
        load_optimizer_state({"policy": opt_pol, "critic": opt_critic}, opt_dir)
    out = Path(cfg.output_dir) if cfg.output_dir is not None and ranks.is_main else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2, default=str))

    first = torch.ones(n, dtype=torch.bool)  # the next decision starts an episode
    hist: list[deque] = [deque(maxlen=max(k - 1, 1)) for _ in range(n)]  # this episode's last K-1 features
    # The previous iteration's last K-1 decisions, so that the critic's windows reach back past it.
    tail_f = torch.zeros(n, k - 1, feature_dim, device=device)
    tail_a = torch.zeros(n, k - 1, pred_dim, device=device)
    tail_valid = torch.zeros(n, k - 1, dtype=torch.bool, device=device)
    tail_first = torch.zeros(n, k - 1, dtype=torch.bool, device=device)
    ep_return = np.zeros(n)
    ep_success = np.zeros(n, dtype=bool)
    history_stats: list[dict[str, float]] = []
    wandb_run = start_wandb(cfg) if ranks.is_main else None
    batch_next = first_batch

    if start >= cfg.iterations:
        logger.warning("Checkpoint at iteration %d >= --iterations=%d: nothing to do", start, cfg.iterations)
    for it in tqdm(range(start + 1, cfg.iterations + 1), desc="ppo", initial=start, total=cfg.iterations,
                   disable=None if ranks.is_main else True):  # fmt: skip
        t0 = time.perf_counter()
        batches, samples = [], []
        feats = torch.zeros(steps, n, feature_dim, device=device)
        values = torch.zeros(steps, n, device=device)
        rewards = torch.zeros(steps, n)
        dones = torch.zeros(steps, n, dtype=torch.bool)
        truncs = torch.zeros(steps, n, dtype=torch.bool)
        firsts = torch.zeros(steps, n, dtype=torch.bool)
        boot = torch.zeros(steps, n)
        finished_returns, finished_success = [], []
        it_steps = 0  # this rank's env steps this iteration
        adapter.eval()
        critic.eval()
        for t in range(steps):
            batch = batch_next
            sample = adapter.rollout(batch, gen)
            f = features_of(batch, sample)
            firsts[t] = first
            for i in range(n):
                if first[i]:
                    hist[i].clear()
            values[t] = stream.step(f, first.to(device))
            feats[t] = f
            batches.append(batch)
            samples.append(sample)
            chunk = pipe.actions(sample.action)
            paused = np.zeros(n, dtype=bool)
            final_obs: dict[int, Any] = {}
            for j in range(exec_steps):
                act = chunk[:, j].astype(np.float32)
                act[paused] = np.nan
                obs, _, term, trunc, info = vec.step(act)
                active = ~paused
                it_steps += int(active.sum())
                ended = (np.asarray(term) | np.asarray(trunc)) & active
                new = step_successes(info, ended) & active & ~ep_success
                ep_success |= new
                rewards[t] += torch.from_numpy(new.astype(np.float32))
                ep_return += new
                for i in np.flatnonzero(ended):
                    if term[i]:
                        dones[t, i] = True
                    else:
                        truncs[t, i] = True
                        final_obs[int(i)] = info["final_obs"][i]
                    finished_returns.append(float(ep_return[i]))
                    finished_success.append(bool(ep_success[i]))
                    ep_return[i], ep_success[i] = 0.0, False
                paused |= ended
            for i in range(n):
                hist[i].append(f[i])
            if final_obs:  # bootstrap values of truncated episodes from their real final observation
                rows = sorted(final_obs)
                fb = pipe.batch(stack_obs([final_obs[i] for i in rows]), rows)
                ff = features_of(fb)
                for r, i in enumerate(rows):
                    boot[t, i] = _window_value(critic, list(hist[i]), ff[r]).cpu()
            first = torch.from_numpy(paused.copy())
            batch_next = pipe.batch(obs)
        # V(s_T) of the observation after the batch (its own window, not added to the stream).
        f_last = features_of(batch_next)
        last_values = torch.stack([
            _window_value(critic, [] if first[i] else list(hist[i]), f_last[i]) for i in range(n)
        ]).cpu()  # fmt: skip
        rollout_time = time.perf_counter() - t0
        env_steps += it_steps if ranks.acc is None else int(ranks.reduce([it_steps], "sum", device)[0])

        adv, returns = gae(rewards, values.cpu(), dones, truncs, last_values, boot, cfg.gamma, cfg.lam)
        adv_n = ppo.normalize_advantages(adv)
        old_lp = torch.stack([adapter.chunk_logprob(s.logprob) for s in samples])  # [T, N]
        # [N, T, executed_steps * A]: the executed part of each chunk, the world head's input.
        exec_actions = torch.stack([s.action[:, :exec_steps].flatten(1) for s in samples], 1).float()
        # Critic windows: [N, K-1+T] with the previous iteration's tail in front.
        c_feats = torch.cat([tail_f, feats.transpose(0, 1)], 1)
        c_actions = torch.cat([tail_a, exec_actions.to(device)], 1)
        c_valid = torch.cat([tail_valid, torch.ones(n, steps, dtype=torch.bool, device=device)], 1)
        c_first = torch.cat([tail_first, firsts.transpose(0, 1).to(device)], 1)

        adapter.train()
        critic.train()
        stats_acc: dict[str, list[float]] = {}
        first_ratio = None
        perm_gen = torch.Generator().manual_seed(cfg.seed * 1000 + it)
        for _epoch in range(cfg.update_epochs):
            perm = torch.randperm(n, generator=perm_gen)
            for mb in perm.chunk(cfg.num_minibatches):
                mb_batch = _cat([_select(b, mb) for b in batches])
                mb_sample = RolloutSample.cat([s[mb.to(s.action.device)] for s in samples]).to(device)
                lp = adapter.chunk_logprob(adapter.logprob(mb_batch, mb_sample))
                loss_pi, st = ppo.policy_loss(
                    lp, old_lp[:, mb].reshape(-1).to(lp.device), adv_n[:, mb].reshape(-1).to(lp.device),
                    clip_low=cfg.clip, clip_high=cfg.clip, dual_clip=cfg.dual_clip,
                )
                if first_ratio is None:
                    ratio = torch.exp(lp.detach() - old_lp[:, mb].reshape(-1).to(lp.device))
                    first_ratio = (ratio.mean().item(), (ratio - 1).abs().max().item())
                if cfg.entropy_coef and hasattr(adapter, "entropy"):
                    ent = adapter.entropy().mean()
                    loss_pi = loss_pi - cfg.entropy_coef * ent
                opt_pol.zero_grad(set_to_none=True)
                loss_pi.backward()
                ranks.average_grads(pol_params)
                st["policy_grad_norm"] = torch.nn.utils.clip_grad_norm_(pol_params, cfg.grad_clip)
                opt_pol.step()

                md = mb.to(device)
                loss_v, vst = critic.loss(
                    c_feats[md], c_valid[md], returns[:, mb].T.to(device), values[:, md].T,
                    actions=c_actions[md][:, :-1], first=c_first[md],
                    value_clip=cfg.value_clip, huber_delta=cfg.huber_delta,
                )  # fmt: skip
                opt_critic.zero_grad(set_to_none=True)
                loss_v.backward()
                ranks.average_grads(critic_params)
                vst["critic_grad_norm"] = torch.nn.utils.clip_grad_norm_(critic_params, cfg.grad_clip)
                opt_critic.step()
                for key, val in {**st, **vst}.items():
                    stats_acc.setdefault(key, []).append(float(val))
        keep = k - 1
        if keep:
            tail_f, tail_a = c_feats[:, -keep:].clone(), c_actions[:, -keep:].clone()
            tail_valid, tail_first = c_valid[:, -keep:].clone(), c_first[:, -keep:].clone()

        stats = {key: float(np.mean(v)) for key, v in stats_acc.items()}
        stats.update(
            iteration=it,
            env_steps=env_steps,
            episodes=len(finished_returns),
            success_rate=float(np.mean(finished_success)) if finished_success else float("nan"),
            episode_return=float(np.mean(finished_returns)) if finished_returns else float("nan"),
            explained_variance=float(ppo.explained_variance(values.cpu(), returns)),
            first_ratio_mean=first_ratio[0],
            first_ratio_max_abs_dev=first_ratio[1],
            env_steps_per_s=n * steps * exec_steps / max(rollout_time, 1e-9),
            reward_mean=float(rewards.mean()),
            iteration_s=time.perf_counter() - t0,
        )
        if hasattr(adapter, "entropy"):
            stats["entropy"] = float(adapter.entropy().detach().mean())
        if ranks.acc is not None:
            _reduce_stats(stats, ranks, device, finished_returns, finished_success)
        history_stats.append(stats)
        if ranks.is_main:
            logger.info(
                "iter %d | env_steps %d | success %.3f | return %.3f | value_loss %.4f | ev %.3f | kl %.2e | "
                "clipfrac %.3f | ratio0 %.6f | entropy %s | %.1f env steps/s", it, env_steps,
                stats["success_rate"], stats["episode_return"], stats.get("value_loss", math.nan),
                stats["explained_variance"], stats.get("approx_kl", math.nan),
                stats.get("clip_fraction", math.nan),
                stats["first_ratio_mean"], f"{stats['entropy']:.3f}" if "entropy" in stats else "-",
                stats["env_steps_per_s"],
            )  # fmt: skip
        if wandb_run is not None:
            wandb_run.log({f"train/{key}": value for key, value in stats.items()}, step=env_steps)
        if out is not None:
            with (out / "logs.jsonl").open("a") as fh:
                fh.write(json.dumps(stats) + "\n")
            opts = {"policy": opt_pol, "critic": opt_critic}
            args = (cfg, out, "last", policy, pre, post, adapter, critic, ckw, opts, it, env_steps)
            _save(*args)
            if cfg.save_freq and it % cfg.save_freq == 0:
                _save(cfg, out, f"{it:06d}", *args[3:])
    if wandb_run is not None:
        wandb_run.finish()
    ranks.barrier()  # the main process's last checkpoint is written before any rank returns
    return history_stats, critic


def start_wandb(cfg: TrainOnPolicyConfig) -> Any:
    """A wandb run for ``--wandb.enable=true`` (None otherwise), configured like lerobot-train's: the
    whole config, resumable by ``--wandb.run_id``; stats are logged per iteration at the env-step count."""
    if not cfg.wandb.enable:
        return None
    import draccus
    import wandb

    w = cfg.wandb
    return wandb.init(
        project=w.project, entity=w.entity, notes=w.notes, id=w.run_id, mode=w.mode, resume="allow",
        dir=str(cfg.output_dir) if cfg.output_dir is not None else None, job_type="train-onpolicy",
        config=draccus.encode(cfg),
    )  # fmt: skip


def _reduce_stats(stats, ranks: Ranks, device, finished_returns, finished_success) -> None:
    """The stats of all ranks: episodes and success / return totals summed (so the rates are over all
    ranks' episodes), env steps/s summed, the first-ratio deviation maxed, the rest averaged."""
    ep, succ, ret = ranks.reduce(
        [len(finished_returns), float(sum(finished_success)), float(sum(finished_returns))], "sum", device
    )
    stats["episodes"] = int(ep)
    stats["success_rate"] = succ / ep if ep else float("nan")
    stats["episode_return"] = ret / ep if ep else float("nan")
    stats["env_steps_per_s"] = ranks.reduce([stats["env_steps_per_s"]], "sum", device)[0]
    stats["first_ratio_max_abs_dev"] = ranks.reduce([stats["first_ratio_max_abs_dev"]], "max", device)[0]
    skip = {"iteration", "env_steps", "episodes", "success_rate", "episode_return", "env_steps_per_s",
            "first_ratio_max_abs_dev"}  # fmt: skip
    keys = sorted(k for k in stats if k not in skip)
    for key, value in zip(keys, ranks.reduce([stats[k] for k in keys], "mean", device), strict=True):
        stats[key] = value


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(TrainOnPolicyConfig, args=argv)
    stats = train(cfg)
    if cfg.output_dir is not None:
        print(f"Checkpoints written to {Path(cfg.output_dir).resolve() / 'checkpoints' / 'last'}")
    if stats:
        print(json.dumps(stats[-1]))
