"""`label-returns`: the written columns and metadata, and every error case (input untouched)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import dir_digest

from lerobot_wcm.constants import RETURNS_META_FILE
from lerobot_wcm.data.dataset_io import DatasetSource
from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns, labels_from_column, main


def _cfg(root, out, **kw) -> LabelReturnsConfig:
    return LabelReturnsConfig(dataset=DatasetSource(repo_id="local/toy", root=str(root)), output_dir=out, **kw)


def _frames(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("x", root=root).hf_dataset.with_format("numpy")


def _episode_tasks(root) -> dict[int, str]:
    """Episode index -> its task string, from the dataset's episode metadata."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    eps = LeRobotDatasetMetadata("x", root=root).episodes
    return {int(e): str(t[0]) for e, t in zip(eps["episode_index"], eps["tasks"], strict=True)}


def test_columns_match_the_definition(labelled_dataset, toy_dataset):
    from lerobot_wcm.data.returns import ReturnDefinition

    frames = _frames(labelled_dataset)
    record = json.loads((labelled_dataset / RETURNS_META_FILE).read_text())
    rd = ReturnDefinition.from_dict(record["definition"])
    ep, t = np.asarray(frames["episode_index"]), np.asarray(frames["frame_index"])
    ret, raw, rew, succ = (np.asarray(frames[k]).reshape(-1) for k in ("return", "return_raw", "reward", "episode_success"))
    src = _frames(toy_dataset)
    task_of = _episode_tasks(labelled_dataset)
    assert len(set(task_of.values())) == 2 and set(rd.c_fail) == set(task_of.values())
    for e in np.unique(ep):
        m = ep == e
        success = bool(np.asarray(src["next.success"])[m].any())
        assert succ[m].all() == success and succ[m].any() == success
        # C_fail of the episode's own task: the longest episode of that task by default.
        task = task_of[int(e)]
        assert rd.c_fail[task] == max(int((ep == e2).sum()) for e2 in np.unique(ep) if task_of[int(e2)] == task)
        expected_last = 0.0 if success else -rd.c_fail[task]
        assert rew[m][np.argmax(t[m])] == expected_last
        order = np.argsort(t[m])
        np.testing.assert_allclose(raw[m][order], np.cumsum(rew[m][order][::-1])[::-1], atol=1e-4)
    assert ret.min() == pytest.approx(-1.0) and ret.max() == pytest.approx(1.0)
    stats = json.loads((labelled_dataset / "meta/stats.json").read_text())
    assert {"return", "return_raw", "reward"} <= set(stats)
    assert record["success_source"] == "column:next.success"


def test_cli_flags_and_json_labels(toy_dataset, tmp_path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    n = LeRobotDatasetMetadata("x", root=toy_dataset).total_episodes
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({str(e): e % 2 == 0 for e in range(n)}))
    out = tmp_path / "out"
    main(
        [
            "--dataset.repo_id=local/toy",
            f"--dataset.root={toy_dataset}",
            f"--success_labels={labels}",
            "--c_fail=300",
            "--gamma=0.99",
            "--normalization=task",
            f"--output_dir={out}",
            "--output_repo_id=me/toy_returns",
        ]
    )
    record = json.loads((out / RETURNS_META_FILE).read_text())
    assert record["definition"]["gamma"] == 0.99 and record["definition"]["normalization"] == "task"
    assert set(record["definition"]["c_fail"].values()) == {300.0}
    assert record["episode_success"] == {str(e): e % 2 == 0 for e in range(n)}
    assert not list(tmp_path.glob(".out.tmp-*")), "staging directory left behind"

    # Recompute every episode's columns from the definition: r = -1 ..., 0 or -300 at the end;
    # G_t = sum_k 0.99^k r_{t+k}; per-task min-max over that task's own G.
    from lerobot_wcm.data.returns import ReturnDefinition

    rd = ReturnDefinition.from_dict(record["definition"])
    frames = _frames(out)
    ep, t = np.asarray(frames["episode_index"]).reshape(-1), np.asarray(frames["frame_index"]).reshape(-1)
    ret, raw, rew = (np.asarray(frames[k], np.float64).reshape(-1) for k in ("return", "return_raw", "reward"))
    task_of = _episode_tasks(out)
    expected_raw = {}
    for e in np.unique(ep):
        length, success = int((ep == e).sum()), int(e) % 2 == 0
        r = np.full(length, -1.0)
        r[-1] = 0.0 if success else -300.0
        expected_raw[int(e)] = np.array([sum(0.99**k * r[s + k] for k in range(length - s)) for s in range(length)])
    bounds = {}
    for task in set(task_of.values()):
        g = np.concatenate([expected_raw[e] for e in expected_raw if task_of[e] == task])
        bounds[task] = g.min(), g.max()
        assert (rd.raw_min[task], rd.raw_max[task]) == pytest.approx(bounds[task])
    for e, g in expected_raw.items():
        m = ep == e
        order = np.argsort(t[m])
        lo, hi = bounds[task_of[e]]
        np.testing.assert_allclose(rew[m][order][-1], 0.0 if e % 2 == 0 else -300.0)
        np.testing.assert_allclose(raw[m][order], g, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(ret[m][order], 2 * (g - lo) / (hi - lo) - 1, rtol=1e-5, atol=1e-5)
    for task in set(task_of.values()):  # each task's own range maps to exactly [-1, 1]
        m = np.array([task_of[int(e)] == task for e in ep])
        assert ret[m].min() == pytest.approx(-1.0, abs=1e-6) and ret[m].max() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    ("case", "error", "match"),
    [
        ("missing_label", ValueError, "no success label"),
        ("unknown_episode", ValueError, "do not exist"),
        ("output_exists", FileExistsError, "already exists"),
        ("output_inside_input", ValueError, "overlaps"),
        ("no_labels_at_all", ValueError, "No success labels"),
        ("already_labelled", ValueError, "already has the columns"),
    ],
)
def test_errors_leave_the_input_untouched(case, error, match, toy_dataset, labelled_dataset, tmp_path):
    root = toy_dataset if case != "already_labelled" else labelled_dataset
    before = dir_digest(root)
    out = tmp_path / "out"
    kw = {}
    if case == "missing_label":
        (tmp_path / "l.json").write_text(json.dumps({"0": True}))
        kw["success_labels"] = tmp_path / "l.json"
    elif case == "unknown_episode":
        (tmp_path / "l.json").write_text(json.dumps({str(e): True for e in range(1000)}))
        kw["success_labels"] = tmp_path / "l.json"
    elif case == "output_exists":
        out.mkdir()
    elif case == "output_inside_input":
        out = root / "nested"
    elif case == "no_labels_at_all":
        kw["success_column"] = None
    if case == "no_labels_at_all":
        # A copy of the dataset without any success column.
        from lerobot.datasets.dataset_tools import remove_feature
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        stripped = tmp_path / "stripped"
        remove_feature(LeRobotDataset("x", root=toy_dataset), "next.success", output_dir=stripped, repo_id="x")
        root, before = stripped, dir_digest(stripped)
    with pytest.raises(error, match=match):
        label_returns(_cfg(root, out, **kw))
    assert dir_digest(root) == before
    if case not in ("output_exists", "output_inside_input"):
        assert not out.exists()


def test_dataset_with_no_episodes_is_refused(tmp_path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_wcm.data.datagen.common import episode_features

    root = tmp_path / "empty"
    LeRobotDatasetMetadata.create(repo_id="x", fps=10, features=episode_features({}, 2, 2), root=root, use_videos=False)
    before = dir_digest(root)
    with pytest.raises(ValueError, match="no episodes"):
        label_returns(_cfg(root, tmp_path / "out"))
    assert dir_digest(root) == before


def test_an_episode_with_several_tasks_is_refused(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.data.datagen.common import episode_features

    root = tmp_path / "multi"
    ds = LeRobotDataset.create(repo_id="x", fps=10, features=episode_features({}, 2, 2), root=root, use_videos=False)
    for task in ("open the drawer", "close the drawer"):
        zeros = np.zeros(2, np.float32)
        ds.add_frame({"observation.state": zeros, "action": zeros, "next.success": np.array([True]), "episode_kind": np.array([0]),
                      "reset_id": np.array([0]), "task": task})
    ds.save_episode()
    ds.finalize()
    before = dir_digest(root)
    with pytest.raises(ValueError, match=r"Episodes \[0\] have several tasks.*close the drawer.*exactly one"):
        label_returns(_cfg(root, tmp_path / "out"))
    assert dir_digest(root) == before and not (tmp_path / "out").exists()


def test_failure_midway_leaves_no_output(toy_dataset, tmp_path, monkeypatch):
    import lerobot.datasets.dataset_tools as tools

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(tools, "recompute_stats", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        label_returns(_cfg(toy_dataset, tmp_path / "out"))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"c_fail": -50.0}, r"--c_fail must be a finite number >= 0.*got -50\.0"),
        ({"c_fail": math.nan}, r"--c_fail must be a finite number >= 0.*got nan"),
        ({"c_fail": math.inf}, r"--c_fail must be a finite number >= 0.*got inf"),
        ({"gamma": 0.0}, r"gamma must be in \(0, 1\], got 0\.0"),
        ({"gamma": 1.5}, r"gamma must be in \(0, 1\], got 1\.5"),
        ({"gamma": math.nan}, r"gamma must be in \(0, 1\], got nan"),
    ],
)
def test_bad_c_fail_or_gamma_is_refused_before_reading_the_dataset(kw, match, toy_dataset, tmp_path, monkeypatch):
    import lerobot.datasets.dataset_metadata as dm

    def no_reading(*a, **k):
        raise AssertionError("the dataset was read before the settings were checked")

    monkeypatch.setattr(dm, "LeRobotDatasetMetadata", no_reading)
    with pytest.raises(ValueError, match=match):
        label_returns(_cfg(toy_dataset, tmp_path / "out", **kw))
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_a_nan_c_fail(toy_dataset, tmp_path):
    before = dir_digest(toy_dataset)
    argv = ["--dataset.repo_id=local/toy", f"--dataset.root={toy_dataset}", "--c_fail=nan", f"--output_dir={tmp_path / 'out'}"]
    with pytest.raises(ValueError, match="--c_fail must be a finite number"):
        main(argv)
    assert dir_digest(toy_dataset) == before and not (tmp_path / "out").exists()


def test_json_label_key_that_is_not_an_episode_index(toy_dataset, tmp_path):
    (tmp_path / "l.json").write_text(json.dumps({"0": True, "ep1": False}))
    with pytest.raises(ValueError, match=r"key 'ep1' is not an episode index.*\"0\": true"):
        label_returns(_cfg(toy_dataset, tmp_path / "out", success_labels=tmp_path / "l.json"))
    assert not (tmp_path / "out").exists()


def test_labels_from_column_on_boolean_like_flags():
    ep = np.array([0, 0, 0, 1, 1, 2, 2])
    flags = np.array([0, 0, 1, 0, 0, np.nan, np.nan])
    # An episode whose frames are all NaN has no label (the caller reports it as missing).
    assert labels_from_column("c", ep, flags) == {0: True, 1: False}
    assert labels_from_column("c", ep, flags[:5].astype(bool).tolist() + [True, False]) == {0: True, 1: False, 2: True}
    with pytest.raises(ValueError, match=r"Episode 1: success column 'c' is NaN at 1 of its 2 frames \(frames \[7\]\)"):
        labels_from_column("c", ep, [0, 0, 1, 0, np.nan, 1, 1], frame_index=np.array([0, 1, 2, 6, 7, 0, 1]))
    with pytest.raises(ValueError, match=r"Episode 2: success column 'c' holds \[0\.5\]"):
        labels_from_column("c", ep, [0, 0, 1, 0, 0, 0.5, 1])
    with pytest.raises(ValueError, match=r"Success column 'c' holds <U3 values"):
        labels_from_column("c", ep, np.array(["yes", "no", "no", "no", "no", "no", "yes"]))


@pytest.fixture(scope="module")
def flagged_dataset(toy_dataset, tmp_path_factory):
    """The toy dataset with broken success columns: one NaN frame (episode 1), an all-NaN episode
    (episode 2), a value 2 (episode 3), and strings."""
    from lerobot.datasets.dataset_tools import modify_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("x", root=toy_dataset)
    cols = ds.hf_dataset.with_format("numpy")
    ep = np.asarray(cols["episode_index"]).reshape(-1)
    t = np.asarray(cols["frame_index"]).reshape(-1)
    success = np.asarray(cols["next.success"]).reshape(-1).astype(np.float32)
    mixed, all_nan, two = success.copy(), success.copy(), success.copy()
    mixed[(ep == 1) & (t == 2)] = np.nan
    all_nan[ep == 2] = np.nan
    two[(ep == 3) & (t == 0)] = 2.0
    text = np.array(["yes" if s else "no" for s in success])
    scalar = {"shape": [1], "names": None}
    add = {
        "flag_mixed_nan": (mixed, {"dtype": "float32", **scalar}),
        "flag_all_nan": (all_nan, {"dtype": "float32", **scalar}),
        "flag_two": (two, {"dtype": "float32", **scalar}),
        "flag_text": (text, {"dtype": "string", **scalar}),
    }
    out = tmp_path_factory.mktemp("flagged") / "toy_flagged"
    modify_features(ds, add_features=add, output_dir=out, repo_id="x")
    return out


@pytest.mark.parametrize(
    ("column", "match"),
    [
        ("flag_mixed_nan", r"Episode 1: success column 'flag_mixed_nan' is NaN at 1 of its \d+ frames \(frames \[2\]\).*--success_labels"),
        ("flag_all_nan", r"Episodes \[2\] have no success label"),
        ("flag_two", r"Episode 3: success column 'flag_two' holds \[2\.0\].*--success_column"),
        ("flag_text", r"Success column 'flag_text' has dtype 'string'.*--success_labels"),
    ],
)
def test_a_broken_success_column_is_an_error_naming_the_episode(column, match, flagged_dataset, tmp_path):
    # Before: NaN frames counted as False (a success could become a failure) and strings failed a float cast.
    before = dir_digest(flagged_dataset)
    with pytest.raises(ValueError, match=match):
        label_returns(_cfg(flagged_dataset, tmp_path / "out", success_column=column))
    assert dir_digest(flagged_dataset) == before and not (tmp_path / "out").exists()
