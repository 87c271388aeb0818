"""`lerobot-wcm collect-rollouts`: run a trained LeRobot policy in MetaWorld and record its episodes.

    lerobot-wcm collect-rollouts --policy=PATH_OR_HUB_ID --tasks='[drawer-open-v3,button-press-v3]' \
        --episodes=10 [--seed=0] [--image_size=64] [--camera=corner2] [--max_steps=60] \
        [--action_repeat=4] [--num_envs=8] [--device=cuda] --output_dir=PATH [--repo_id=local/wcm_rollouts] \
        [--merge_with.repo_id=REPO --merge_with.root=PATH]

The rollout half of the off-policy loop (train critic -> label advantages -> update policy ->
collect rollouts -> repeat). The episodes run in LeRobot's env factory: ``--env.type=metaworld_wcm``
(`lerobot_wcm.envs.metaworld`) with ``--obs_type`` (``pixels_agent_pos`` by default, or ``state``:
hand and objects, no rendering), ``--num_envs`` side by side in a
gymnasium vector env, observations and actions through the path ``lerobot-eval`` uses
(`lerobot_wcm.envs.vector.Pipeline`). They are recorded exactly like the MetaWorld generator's
(`lerobot_wcm.data.datagen.metaworld`): same env, camera, image flip, 4-D current-frame proprioception,
action hold and env-true `next.success`, ending at the first success or `max_steps`. Their episode
kind is "rollout", so they merge with generated data and go through `label-returns` unchanged.
The sim flags default to the generator's defaults; they must match the policy's training data.

Seeds: episode i of a task starts from the reset state drawn from
``numpy.random.default_rng([seed, ROLLOUT_STREAM, crc32(task), i])``. ROLLOUT_STREAM is a tag the
generator never uses, so rollouts never reuse its reset states, and keying on the task name (not
its position in --tasks) gives a task the same resets whatever else is evaluated. The reset_id
column is a 56-bit hash of that key: unique across tasks, seeds and collection rounds, and shared
only by rollouts from the same reset state. Torch is seeded from the first episode's reset_id at each
batch start, so stochastic policies are reproducible for a given --num_envs (and a deterministic policy
gives the same episodes whatever --num_envs is, up to float rounding of batched matmuls).

Success rates per task and overall go to stdout and to meta/wcm_rollouts.json. With --merge_with
the output is a new dataset: the previous episodes first, then the rollouts (the previous
dataset is only read). Without --output_dir nothing is written: the command is then a policy
evaluator, also available as `evaluate_policy()`.

Everything that could make the write or the merge fail is checked before the first simulated step
(the output path, the merge input's features, fps, robot type and files, the policy's inputs), so
that a mistake never costs a whole collection run.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import tempfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lerobot_wcm.constants import ROLLOUT_KIND, ROLLOUTS_META_FILE
from lerobot_wcm.data.datagen import metaworld as mw
from lerobot_wcm.data.datagen.common import Episode, write_dataset
from lerobot_wcm.data.dataset_io import DatasetSource, atomic_output_dir, check_output_dir, command_line
from lerobot_wcm.data.hub import HubFlags, publish


def _generator_default(name: str) -> Any:
    """The MetaWorld generator's default for a flag: rollouts look like its data unless told otherwise."""
    f = next(f for f in fields(mw.MetaWorldGenConfig) if f.name == name)
    return f.default_factory() if f.default is MISSING else f.default


@dataclass
class CollectRolloutsConfig(HubFlags):
    # Policy: a lerobot-train output dir, a pretrained_model dir, or a Hub repo id.
    policy: str
    # Where the rollouts dataset is written (must not exist); None only evaluates.
    output_dir: Path | None = None
    tasks: list[str] = field(default_factory=lambda: _generator_default("tasks"))
    # Episodes per task.
    episodes: int = 10
    seed: int = 0
    # The sim flags below must match the policy's training data (the generator's defaults).
    image_size: int = _generator_default("image_size")
    camera: str = _generator_default("camera")
    obs_type: str = _generator_default("obs_type")
    max_steps: int = _generator_default("max_steps")
    action_repeat: int = _generator_default("action_repeat")
    repo_id: str = "local/wcm_rollouts"
    # A previous dataset (e.g. the generated one, or the last round's output): the output then
    # holds its episodes followed by the new rollouts.
    merge_with: DatasetSource | None = None
    # Where the policy runs; None keeps its saved device.
    device: str | None = None
    # Envs run side by side (LeRobot's env factory, one vector env per task): episodes i..i+num_envs-1
    # of a task run as one batch. The episodes do not depend on it for a deterministic policy.
    num_envs: int = 1
    use_async_envs: bool = False


def _sim_config(cfg: CollectRolloutsConfig) -> mw.MetaWorldGenConfig:
    """The generator config with the same sim settings, for its validation and fps."""
    keys = ("tasks", "image_size", "camera", "obs_type", "seed", "max_steps", "action_repeat")
    return mw.MetaWorldGenConfig(output_dir=Path(), **{k: getattr(cfg, k) for k in keys})


def _validate(cfg: CollectRolloutsConfig) -> None:
    mw._validate(_sim_config(cfg))
    if cfg.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {cfg.episodes}")
    if cfg.num_envs < 1:
        raise ValueError(f"--num_envs must be >= 1, got {cfg.num_envs}")
    repeated = sorted({t for t in cfg.tasks if cfg.tasks.count(t) > 1})
    if repeated:
        # Resets are keyed on the task name, so a repeat would record the same episodes again.
        raise ValueError(
            f"--tasks lists {repeated} more than once; its episodes would start from the same reset "
            "states again. List each task once and raise --episodes for more episodes per task."
        )


def check_policy_fits_env(policy_config: Any, camera: str, image_size: int, obs_type: str = "pixels_agent_pos") -> None:
    """Raise if the policy reads inputs the env does not give, or gives other shapes than it expects."""
    from lerobot.envs.utils import env_to_policy_features

    from lerobot_wcm.envs.metaworld import MetaWorldWCMEnv

    env = MetaWorldWCMEnv(obs_type=obs_type, image_size=image_size, camera=camera)
    provided = {key: tuple(f.shape) for key, f in env_to_policy_features(env).items() if key != "action"}
    needed = {key: tuple(ft.shape) for key, ft in policy_config.input_features.items()}
    missing = sorted(set(needed) - set(provided))
    if missing:
        views = [k.removeprefix("observation.images.") for k in missing if k.startswith("observation.images.")]
        hint = f" Pass --camera={views[0]} if it was trained on that view." if views else ""
        if any(not k.startswith("observation.images.") for k in missing):
            hint += " Pass the --obs_type of its training data (state, pixels_agent_pos or pixels_state)."
        raise ValueError(
            f"The policy needs the input(s) {missing}, which the MetaWorld env does not provide "
            f"(it gives {sorted(provided)}).{hint}"
        )
    wrong = {key: (needed[key], provided[key]) for key in needed if needed[key] != provided[key]}
    if wrong:
        raise ValueError(
            f"Input shapes differ, policy vs env: {wrong}. Set --image_size to the size of the policy's "
            "training images."
        )
    action = policy_config.output_features.get("action")
    if action is None or tuple(action.shape) != (4,):
        raise ValueError(f"The policy must output a 4-D MetaWorld action; its action feature is {action}.")


def load_policy(name_or_path: str, device: str | None = None) -> tuple[Any, Any, Any]:
    """A LeRobot policy in eval mode with the pre/post processors saved next to it."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from lerobot_wcm.critic.loading import read_pretrained_config

    # Plugin policy types (ours: weighted_act, recap_pi05, ...) register on discovery, as in lerobot-eval.
    register_third_party_plugins()
    source, config = read_pretrained_config(PreTrainedConfig, name_or_path, what="policy")
    if device is not None:
        config.device = device
    policy = get_policy_class(config.type).from_pretrained(source, config=config)
    policy.eval()
    overrides = {"device_processor": {"device": str(config.device)}}
    pre, post = make_pre_post_processors(config, pretrained_path=source, preprocessor_overrides=overrides)
    return policy, pre, post


def env_config(cfg: CollectRolloutsConfig, task: str) -> Any:
    """The ``--env.type=metaworld_wcm`` config that records what the generator records."""
    from lerobot_wcm.envs.metaworld import MetaWorldWCMEnv

    return MetaWorldWCMEnv(task=task, action_repeat=cfg.action_repeat, episode_length=cfg.max_steps,
                           obs_type=cfg.obs_type, image_size=cfg.image_size, camera=cfg.camera)  # fmt: skip


def _policy_actor(policy: Any, pipe: Any) -> Callable[[dict, Any], np.ndarray]:
    """The policy on a vector env's observation: one batched ``select_action`` -> [N, 4] env actions."""
    import torch

    def act(obs: dict, vec: Any) -> np.ndarray:
        with torch.inference_mode():
            action = policy.select_action(pipe.batch(obs))
        return pipe.actions(action.unsqueeze(1))[:, 0]

    return act


def _reset_key(seed: int, task: str, episode: int) -> list[int]:
    return [seed, mw.ROLLOUT_STREAM, zlib.crc32(task.encode()), episode]


def _reset_id(key: list[int]) -> int:
    return int.from_bytes(hashlib.blake2b(json.dumps(key).encode(), digest_size=7).digest(), "big")


def _rollouts(
    cfg: CollectRolloutsConfig, policy: Any, pre: Any, post: Any
) -> Iterator[tuple[str, int, np.ndarray, mw._Rollout]]:
    """(task, reset_id, rand_vec, rollout) for every episode, task by task, ``num_envs`` at a time."""
    import torch
    from lerobot.envs.factory import make_env_pre_post_processors

    from lerobot_wcm.envs.vector import Pipeline, make_vector_env

    for task in cfg.tasks:
        env_cfg = env_config(cfg, task)
        n = min(cfg.num_envs, cfg.episodes)
        vec = make_vector_env(env_cfg, n, cfg.use_async_envs)
        try:
            env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
            actor = _policy_actor(policy, Pipeline(pre, post, env_pre, env_post, [mw.task_instruction(task)] * n))
            for start in range(0, cfg.episodes, n):
                keys = [_reset_key(cfg.seed, task, i) for i in range(start, min(start + n, cfg.episodes))]
                # A last, smaller batch pads with its own last episode; the copies are not recorded.
                vec.set_attr("reset_key", keys + [keys[-1]] * (n - len(keys)))
                obs, _ = vec.reset()
                rand_vecs = vec.get_attr("rand_vec")
                policy.reset()  # drops the previous batch's action queue / observation history
                torch.manual_seed(_reset_id(keys[0]))
                for i, ro in enumerate(_run_batch(vec, obs, actor, cfg.max_steps, cfg.camera)[: len(keys)]):
                    yield task, _reset_id(keys[i]), np.asarray(rand_vecs[i]), ro
        finally:
            vec.close()


def _run_batch(vec: Any, obs: dict, actor: Callable, max_steps: int, camera: str) -> list[mw._Rollout]:
    """Step every env until its episode ends (a success, or ``max_steps``); an ended env is held
    (ChunkGate) while the others go on. Frame t records o_t, a_t and the env's success after a_t."""
    from lerobot_wcm.envs.vector import step_successes

    n = vec.num_envs
    out = [mw._Rollout([], [], [], []) for _ in range(n)]
    running = np.ones(n, dtype=bool)
    for _ in range(max_steps):
        action = np.asarray(actor(obs, vec), dtype=np.float32)
        for i in np.flatnonzero(running):
            if "pixels" in obs:
                out[i].images.append(obs["pixels"][camera][i])
            if "environment_state" in obs:
                out[i].env_states.append(np.asarray(obs["environment_state"][i], dtype=np.float32))
            out[i].states.append(np.asarray(obs["agent_pos"][i], dtype=np.float32))
            out[i].actions.append(np.clip(action[i], -1.0, 1.0))
        action[~running] = np.nan
        obs, _, terminated, truncated, info = vec.step(action)
        ended = (np.asarray(terminated) | np.asarray(truncated)) & running
        success = step_successes(info, ended)
        for i in np.flatnonzero(running):
            out[i].successes.append(bool(success[i]))
        running &= ~ended
        if not running.any():
            break
    return out


def _summary(episodes: list[dict]) -> dict:
    n = len(episodes)  # >= 1: every task runs --episodes >= 1
    successes = sum(ep["success"] for ep in episodes)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n,
        "mean_length": float(np.mean([ep["length"] for ep in episodes])),
    }


def _report(cfg: CollectRolloutsConfig, episodes: list[dict]) -> dict:
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("output_dir", "merge_with")}
    overall = _summary(episodes)
    return {
        **settings,
        "fps": mw.fps(_sim_config(cfg)),
        "success_rate": overall["success_rate"],  # the benchmark number, also in "overall"
        "per_task": {t: _summary([ep for ep in episodes if ep["task"] == t]) for t in cfg.tasks},
        "overall": overall,
        # Enough to replay any rollout: its reset state, and its actions from the dataset.
        "rollouts": episodes,
        # What ran (the dataset card shows it).
        "command": command_line(),
    }


def _as_episodes(rollouts: Iterator, image_key: str, obs_type: str, records: list[dict]) -> Iterator[Episode]:
    """Dataset episodes from rollouts; appends each one's record to `records`."""
    for task, reset_id, rand_vec, ro in rollouts:
        record = {"task": task, "reset_id": reset_id, "rand_vec": rand_vec.tolist()}
        records.append({**record, "success": ro.success, "length": len(ro.actions)})
        yield ro.to_episode(task, ROLLOUT_KIND, reset_id, image_key, obs_type)


def _check_mergeable(cfg: CollectRolloutsConfig) -> tuple[Any, dict | None]:
    """The metadata of --merge_with and its own rollouts report (None if it has none), after checking
    everything `_merge` needs, so that the merge cannot fail once the rollouts have run."""
    from lerobot.datasets.aggregate import merge_video_feature_info_for_aggregate, validate_all_metadata
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import features_equal_for_merge
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import DEFAULT_FEATURES

    src = cfg.merge_with
    meta = LeRobotDatasetMetadata(src.repo_id, root=src.root, revision=src.revision)

    def spec(features: dict) -> dict:
        return {k: (v["dtype"], tuple(v["shape"])) for k, v in features.items() if k not in DEFAULT_FEATURES}

    theirs, ours = spec(meta.features), spec(mw.dataset_features(cfg.camera, cfg.image_size, cfg.obs_type))
    differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
    if differ:
        raise ValueError(
            f"Cannot append rollouts to {meta.root}: features {differ} differ (dataset: "
            f"{ {k: theirs.get(k) for k in differ} }, rollouts: { {k: ours.get(k) for k in differ} }). Merge with "
            "an unlabelled dataset of the same --obs_type, --camera and --image_size, and label returns after merging."
        )
    if meta.fps != mw.fps(_sim_config(cfg)):
        raise ValueError(
            f"{meta.root} is at {meta.fps} fps; set --action_repeat={mw.CONTROL_HZ // meta.fps} to match it."
        )
    # The rest of what aggregate_datasets requires (every feature entry, names included; robot type),
    # against the metadata the rollouts will have, built by LeRobot as write_dataset builds it.
    with tempfile.TemporaryDirectory() as tmp:
        rollout_meta = LeRobotDatasetMetadata.create(
            repo_id=cfg.repo_id, fps=meta.fps, features=mw.dataset_features(cfg.camera, cfg.image_size, cfg.obs_type),
            root=Path(tmp) / "rollouts", use_videos=False,
        )  # fmt: skip
        a, b = meta.features, rollout_meta.features
        differ = sorted(
            k
            for k in set(a) | set(b)
            if k not in a or k not in b or not features_equal_for_merge({k: a[k]}, {k: b[k]})
        )
        if differ:
            raise ValueError(
                f"Cannot append rollouts to {meta.root}: the entries of {differ} differ (dataset: "
                f"{ {k: a.get(k) for k in differ} }, rollouts: { {k: b.get(k) for k in differ} }). Merge with "
                "a dataset written by the MetaWorld generator (`lerobot-wcm make-dataset`) or by collect-rollouts."
            )
        if meta.robot_type != rollout_meta.robot_type:
            raise ValueError(
                f"Cannot append rollouts to {meta.root}: its robot_type is {meta.robot_type!r}, the rollouts' "
                f"{rollout_meta.robot_type!r}. Merge with a MetaWorld dataset."
            )
        try:  # LeRobot's own checks, should they ever go beyond the ones above
            validate_all_metadata([meta, rollout_meta])
            merge_video_feature_info_for_aggregate([meta, rollout_meta])
        except ValueError as e:
            raise ValueError(f"Cannot append rollouts to {meta.root}: {e}") from e
    # The merge copies the data files: get the whole dataset now (a Hub dataset may have only its
    # metadata locally), as the other tools do.
    LeRobotDataset(src.repo_id, root=meta.root, revision=src.revision)
    record = Path(meta.root) / ROLLOUTS_META_FILE
    past = None
    if record.is_file():
        try:
            past = json.loads(record.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(
                f"{record} is not valid JSON ({e}): restore it, or merge with a copy without it."
            ) from e
        if not isinstance(past, dict):
            raise ValueError(f"{record} holds a {type(past).__name__}, not a collect-rollouts report.")
    return meta, past


def _merge(previous: Any, part: Path, out: Path, repo_id: str) -> None:
    """Write `previous` then the rollouts at `part` as one dataset at `out`, with previous's wcm records."""
    from lerobot.datasets.aggregate import aggregate_datasets

    # merge_datasets() is this call plus loading the result, which we do not need.
    aggregate_datasets([previous.repo_id, repo_id], repo_id, roots=[Path(previous.root), part], aggr_root=out)
    for extra in sorted((Path(previous.root) / "meta").glob("wcm_*.json")):
        if extra.name != Path(ROLLOUTS_META_FILE).name:
            shutil.copy2(extra, out / "meta" / extra.name)


def collect_rollouts(cfg: CollectRolloutsConfig) -> dict:
    """Run the rollouts of `cfg`, write them if `cfg.output_dir` is set; return the success report."""
    # Every check that can fail comes before the first simulated step.
    _validate(cfg)
    previous = past = None
    if cfg.output_dir is not None:
        check_output_dir(cfg.output_dir)
        if cfg.merge_with is not None:
            previous, past = _check_mergeable(cfg)
            check_output_dir(cfg.output_dir, [previous.root])
    elif cfg.merge_with is not None or cfg.push_to_hub:
        raise ValueError("--merge_with and --push_to_hub need an --output_dir for the dataset they write.")
    policy, pre, post = load_policy(cfg.policy, cfg.device)
    check_policy_fits_env(policy.config, cfg.camera, cfg.image_size, cfg.obs_type)

    records: list[dict] = []
    total = len(cfg.tasks) * cfg.episodes
    episodes = _as_episodes(_rollouts(cfg, policy, pre, post), mw.image_key(cfg.camera), cfg.obs_type, records)
    if cfg.output_dir is None:
        with contextlib.closing(episodes):
            for _ in tqdm(episodes, total=total, desc="Rollouts", unit="ep"):
                pass  # running the episodes fills `records`
        return _report(cfg, records)

    fps = mw.fps(_sim_config(cfg))
    meta = {"generator": "collect-rollouts", "policy": cfg.policy, "fps": fps}
    with atomic_output_dir(cfg.output_dir, [Path(previous.root)] if previous else []) as work:
        # With a merge the rollouts go to a scratch dataset next to the output first; the
        # staging directory (and the scratch copy with it) is removed either way. The scratch
        # name is the output's plus a suffix, so it can never be the output's own (review B3).
        part = work if previous is None else work.with_name(f"{work.name}.part")
        with contextlib.closing(episodes):
            write_dataset(part, cfg.repo_id, fps, mw.dataset_features(cfg.camera, cfg.image_size, cfg.obs_type), episodes, total, meta)
        report = _report(cfg, records)
        if previous is not None:
            _merge(previous, part, work, cfg.repo_id)
            report["merged_with"] = {**asdict(cfg.merge_with), "episodes": previous.total_episodes}
            report["first_episode_index"] = previous.total_episodes
            # The reports of the rounds already in the buffer, oldest first.
            report["previous_rounds"] = [*past.pop("previous_rounds", []), past] if past else []
        (work / ROLLOUTS_META_FILE).write_text(json.dumps(report, indent=2))
    publish(cfg, cfg.output_dir, cfg.repo_id)
    return report


def evaluate_policy(
    policy_path: str | Path, tasks: list[str], episodes: int, seed: int = 0, **options: Any
) -> dict:
    """Success rates of a policy over `episodes` MetaWorld rollouts per task, seeded by `seed`.

    `options` are further `CollectRolloutsConfig` fields (image_size, camera, max_steps, device...);
    nothing is written unless `output_dir` is one of them. Returns the report of `collect_rollouts`:
    report["success_rate"] (overall), report["per_task"][task]["success_rate"], "mean_length", ...
    """
    cfg = CollectRolloutsConfig(policy=str(policy_path), tasks=list(tasks), episodes=episodes, seed=seed, **options)
    return collect_rollouts(cfg)


def format_report(report: dict) -> str:
    rows = [*report["per_task"].items(), ("overall", report["overall"])]
    width = max(len(name) for name, _ in rows)
    lines = [f"{'task':<{width}}  episodes  success_rate  mean_length"]
    lines += [f"{name:<{width}}  {s['episodes']:>8}  {s['success_rate']:>12.3f}  {s['mean_length']:>11.1f}" for name, s in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(CollectRolloutsConfig, args=argv)
    report = collect_rollouts(cfg)
    print(format_report(report))
    if cfg.output_dir is not None:
        print(f"Rollouts dataset written to {Path(cfg.output_dir).expanduser().resolve()} ({ROLLOUTS_META_FILE})")
