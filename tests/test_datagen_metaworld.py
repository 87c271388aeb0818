"""The MetaWorld generator: episode mix, env-true success labels, reset pairing, determinism."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

import pandas as pd  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from lerobot_wcm.constants import EPISODE_KIND_KEY, EPISODE_KINDS, RESET_ID_KEY, SUCCESS_KEY  # noqa: E402
from lerobot_wcm.data.datagen import metaworld as mw  # noqa: E402

# button-press: the shortest scripted successes (14-17 frames at the default action_repeat of 4),
# so a short max_steps still has them.
TASK = "button-press-v3"
IMAGE_KEY = "observation.images.corner2"
MAX_STEPS = 25


def _cfg(output_dir: Path, **kw) -> mw.MetaWorldGenConfig:
    defaults = dict(tasks=[TASK], episodes_per_kind=2, image_size=32, max_steps=MAX_STEPS, seed=0)
    return mw.MetaWorldGenConfig(output_dir=output_dir, **{**defaults, **kw})


def _frames(root: Path) -> pd.DataFrame:
    return pd.concat(pd.read_parquet(f) for f in sorted((root / "data").rglob("*.parquet")))


def _episodes(df: pd.DataFrame) -> dict[int, pd.DataFrame]:
    return {int(i): ep.sort_values("frame_index") for i, ep in df.groupby("episode_index")}


def _col(ep: pd.DataFrame, key: str) -> np.ndarray:
    """A column as [T, D] (LeRobot stores shape-[1] features as scalars)."""
    return np.stack(ep[key].to_numpy()).reshape(len(ep), -1)


def _kind(ep: pd.DataFrame) -> str:
    return EPISODE_KINDS[int(_col(ep, EPISODE_KIND_KEY)[0, 0])]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return mw.generate(_cfg(tmp_path_factory.mktemp("mw") / "ds"))


@pytest.fixture(scope="module")
def episodes(dataset) -> dict[int, pd.DataFrame]:
    return _episodes(_frames(dataset))


def test_requested_mix_of_kinds(dataset, episodes):
    kinds = [_kind(ep) for ep in episodes.values()]
    assert sorted(kinds) == sorted(EPISODE_KINDS * 2)
    for ep in episodes.values():  # the kind is written on every frame
        assert len(np.unique(_col(ep, EPISODE_KIND_KEY))) == 1
    meta = json.loads((dataset / "meta/wcm_generation.json").read_text())
    assert {k: v["episodes"] for k, v in meta["counts_per_task"][TASK].items()} == dict.fromkeys(
        EPISODE_KINDS, 2
    )
    assert meta["config"]["tasks"] == [TASK]


def test_success_column_is_the_envs(dataset, episodes):
    meta = json.loads((dataset / "meta/wcm_generation.json").read_text())
    rand_vecs = {r["reset_id"]: r["rand_vec"] for r in meta["resets"]}
    env = mw._make_env(TASK, "corner2", 32)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for ep in episodes.values():
                success = _col(ep, SUCCESS_KEY)[:, 0]
                # Only the last frame may be a success; a failure runs to max_steps.
                assert not success[:-1].any()
                assert success[-1] or len(ep) == MAX_STEPS
                # Replaying the recorded actions (each held for action_repeat control steps, up
                # to a success) from the recorded reset state gives the same states and the same
                # success flags in the env.
                repeat = mw.MetaWorldGenConfig(output_dir=Path()).action_repeat
                obs = mw._reset(env, rand_vecs[int(_col(ep, RESET_ID_KEY)[0, 0])], MAX_STEPS * repeat)
                for state, action, succ in zip(
                    _col(ep, "observation.state"), _col(ep, "action"), success, strict=True
                ):
                    np.testing.assert_array_equal(obs[:4].astype(np.float32), state)
                    for _ in range(repeat):
                        obs, _, _, _, info = env.step(action)
                        if info["success"]:
                            break
                    assert bool(info["success"]) == succ
    finally:
        env.close()
    env_successes = dict.fromkeys(EPISODE_KINDS, 0)
    for ep in episodes.values():
        env_successes[_kind(ep)] += bool(_col(ep, SUCCESS_KEY)[-1, 0])
    assert env_successes["success"] == 2  # the scripted policy solves button-press
    assert env_successes["random"] == 0 and env_successes["stall"] == 0
    assert {k: v["env_successes"] for k, v in meta["counts"].items()} == env_successes


def test_stall_shares_reset_with_its_success(episodes):
    by_reset: dict[int, list[pd.DataFrame]] = {}
    for ep in episodes.values():
        by_reset.setdefault(int(_col(ep, RESET_ID_KEY)[0, 0]), []).append(ep)
    for eps in by_reset.values():
        kinds = sorted(_kind(ep) for ep in eps)
        # Either a success and its stall, or a single episode of another kind.
        assert kinds == ["stall", "success"] or kinds in (["near_success"], ["random"])
        if len(eps) == 2:  # same reset state: same first frame, and the stall stops moving
            np.testing.assert_array_equal(
                _col(eps[0], "observation.state")[0], _col(eps[1], "observation.state")[0]
            )
            assert eps[0][IMAGE_KEY].iloc[0]["bytes"] == eps[1][IMAGE_KEY].iloc[0]["bytes"]


def _freeze_steps(episodes: dict[int, pd.DataFrame]) -> list[tuple[int, int]]:
    """(first frame whose action leaves the scripted one, paired success length) per stall."""
    by_reset: dict[int, dict[str, pd.DataFrame]] = {}
    for ep in episodes.values():
        by_reset.setdefault(int(_col(ep, RESET_ID_KEY)[0, 0]), {})[_kind(ep)] = ep
    out = []
    for pair in by_reset.values():
        if "stall" in pair:
            stall, success = _col(pair["stall"], "action"), _col(pair["success"], "action")
            n = len(success)
            first_diff = int(np.argmax(np.any(stall[:n] != success, axis=1)))
            out.append((first_diff, n))
    return out


@pytest.mark.parametrize("freeze_range", [(0.2, 0.8), (0.1, 0.3)])
def test_stall_freezes_in_its_range(freeze_range, dataset, tmp_path):
    if freeze_range != mw.MetaWorldGenConfig.stall_freeze_range:  # the default is the module dataset
        dataset = mw.generate(_cfg(tmp_path / "ds", stall_freeze_range=freeze_range))
    freezes = _freeze_steps(_episodes(_frames(dataset)))
    assert len(freezes) == 2
    lo, hi = freeze_range
    for step, n in freezes:  # the policy runs for `step` frames, then holds still
        assert max(1, int(lo * n)) <= step < max(int(lo * n) + 1, int(hi * n)), (step, n)


def test_stall_freeze_range_from_the_cli_and_checked(tmp_path):
    import draccus

    cfg = draccus.parse(mw.MetaWorldGenConfig, args=[f"--output_dir={tmp_path / 'x'}", "--stall_freeze_range=[0.2,0.5]"])
    assert tuple(cfg.stall_freeze_range) == (0.2, 0.5)
    with pytest.raises(ValueError, match="stall_freeze_range"):
        mw.generate(_cfg(tmp_path / "out", stall_freeze_range=(0.5, 0.2)))
    assert not (tmp_path / "out").exists()


def test_features_and_lerobot_loading(dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["fps"] == 20  # 80 Hz control, each action held for 4 steps
    assert info["features"]["observation.state"]["shape"] == [4]  # hand xyz + gripper, current frame only
    assert info["features"]["action"]["shape"] == [4]
    assert info["features"][IMAGE_KEY]["shape"] == [32, 32, 3]
    ds = LeRobotDataset("local/wcm_metaworld", root=dataset)
    item = ds[0]
    assert item[IMAGE_KEY].shape == (3, 32, 32)
    assert item["observation.state"].shape == (4,)
    assert item["task"] == mw.task_instruction(TASK) == "Press a button"


def test_deterministic_and_independent_of_workers(tmp_path):
    # Three groups on two worker processes: a group can finish before an earlier one, and must
    # still be written in its place, from its own seeds.
    tiny = dict(episodes_per_kind=3, max_steps=10)
    a = mw.generate(_cfg(tmp_path / "a", **tiny))
    b = mw.generate(_cfg(tmp_path / "b", num_workers=2, **tiny))
    c = mw.generate(_cfg(tmp_path / "c", seed=1, **tiny))

    def tables(root):
        return [pq.read_table(f) for f in sorted((root / "data").rglob("*.parquet"))]

    assert tables(a) and all(x.equals(y) for x, y in zip(tables(a), tables(b), strict=True))
    assert _frames(a)["episode_index"].nunique() == 3 * len(EPISODE_KINDS)

    def resets(root):
        return json.loads((root / "meta/wcm_generation.json").read_text())["resets"]

    assert resets(a) == resets(b) and len(resets(a)) == 9
    assert not _frames(a)["observation.state"].equals(_frames(c)["observation.state"])


def test_unknown_task_raises_before_writing(tmp_path):
    with pytest.raises(ValueError, match="drawer-open-v3"):  # the message lists the valid names
        mw.generate(_cfg(tmp_path / "out", tasks=[TASK, "drawer-opne-v3"]))
    assert not (tmp_path / "out").exists()
    assert list(tmp_path.iterdir()) == []


def test_existing_output_dir_is_refused(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(FileExistsError):
        mw.generate(_cfg(tmp_path / "out"))


def test_task_instruction_fallback():
    assert mw.task_instruction("drawer-open-v3") == "Open a drawer"
    assert mw.task_instruction("my-new-task-v3") == "My new task"


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory) -> Path:
    """`--obs_type=state --demo_noise=[0.3,2.0]`: no camera, the env state, two noisy demos per group."""
    return mw.generate(_cfg(tmp_path_factory.mktemp("mw_state") / "ds", obs_type="state", demo_noise=[0.3, 2.0]))


def test_state_obs_records_the_env_state_and_no_image(state_dataset, dataset):
    from lerobot_wcm.envs.metaworld import MetaWorldWCMEnv, dataset_features

    features = json.loads((state_dataset / "meta/info.json").read_text())["features"]
    assert IMAGE_KEY not in features and features[mw.ENV_STATE_KEY]["shape"] == [mw.ENV_STATE_DIM]
    env_features = dataset_features(MetaWorldWCMEnv(obs_type="state"))  # what the state env's rollouts hold
    assert {k: features[k]["shape"] for k in env_features} == {k: v["shape"] for k, v in env_features.items()}
    # Rendering changes nothing in the dynamics: the pixel dataset's episodes of the same seed have the
    # same states, actions and successes (the first 4 kinds come in the same order).
    pixels, state = _episodes(_frames(dataset)), _episodes(_frames(state_dataset))
    same = [i for i, ep in state.items() if _kind_name(ep) != "noisy"]
    for i_px, i_st in zip(pixels, same, strict=True):
        for key in ("observation.state", "action", SUCCESS_KEY):
            np.testing.assert_array_equal(_col(pixels[i_px], key), _col(state[i_st], key))
    # The env state is the current frame's objects and goal: the button moves only once pressed.
    env_state = _col(next(iter(state.values())), mw.ENV_STATE_KEY)
    assert env_state.shape[1] == 17 and np.isfinite(env_state).all()


def _kind_name(ep: pd.DataFrame) -> str:
    from lerobot_wcm.constants import ALL_EPISODE_KINDS

    return ALL_EPISODE_KINDS[int(_col(ep, EPISODE_KIND_KEY)[0, 0])]


def test_noisy_demos_start_where_their_success_does_and_are_deterministic(state_dataset, tmp_path):
    episodes = _episodes(_frames(state_dataset))
    by_kind: dict[str, list] = {}
    for ep in episodes.values():
        by_kind.setdefault(_kind_name(ep), []).append(ep)
    assert {k: len(v) for k, v in by_kind.items()} == {"success": 2, "stall": 2, "near_success": 2, "random": 2, "noisy": 4}
    successes = {int(_col(ep, RESET_ID_KEY)[0, 0]): ep for ep in by_kind["success"]}
    for ep in by_kind["noisy"]:
        clean = successes[int(_col(ep, RESET_ID_KEY)[0, 0])]  # the same reset state as a success
        np.testing.assert_array_equal(_col(ep, "observation.state")[0], _col(clean, "observation.state")[0])
        assert not np.array_equal(_col(ep, "action")[0], _col(clean, "action")[0])  # noise on the same observation
    # Levels come in order (0.3, then 2.0) per group: the larger noise strays further from the
    # scripted first action (from the same observation).
    def stray(ep):
        clean = successes[int(_col(ep, RESET_ID_KEY)[0, 0])]
        return np.abs(_col(ep, "action")[0] - _col(clean, "action")[0]).mean()

    assert np.mean([stray(ep) for ep in by_kind["noisy"][0::2]]) < np.mean([stray(ep) for ep in by_kind["noisy"][1::2]])
    counts = json.loads((state_dataset / "meta/wcm_generation.json").read_text())["counts_per_task"][TASK]
    assert counts["noisy"]["episodes"] == 4
    again = mw.generate(_cfg(tmp_path / "again", obs_type="state", demo_noise=[0.3, 2.0]))
    tables = [[pq.read_table(f) for f in sorted((root / "data").rglob("*.parquet"))] for root in (state_dataset, again)]
    assert all(x.equals(y) for x, y in zip(*tables, strict=True))


def test_bad_obs_type_and_demo_noise_are_refused(tmp_path):
    with pytest.raises(ValueError, match="--obs_type must be one of"):
        mw.generate(_cfg(tmp_path / "a", obs_type="depth"))
    with pytest.raises(ValueError, match="--demo_noise must list action-noise stds > 0"):
        mw.generate(_cfg(tmp_path / "b", demo_noise=[0.5, -1.0]))
    assert list(tmp_path.iterdir()) == []
