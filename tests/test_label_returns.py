"""`label-returns`: the written columns and metadata, and every error case (input untouched)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import dir_digest

from lerobot_wcm.constants import RETURNS_META_FILE
from lerobot_wcm.data.dataset_io import DatasetSource
from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns, main


def _cfg(root, out, **kw) -> LabelReturnsConfig:
    return LabelReturnsConfig(dataset=DatasetSource(repo_id="local/toy", root=str(root)), output_dir=out, **kw)


def _frames(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("x", root=root).hf_dataset.with_format("numpy")


def test_columns_match_the_definition(labelled_dataset, toy_dataset):
    from lerobot_wcm.data.returns import ReturnDefinition

    frames = _frames(labelled_dataset)
    record = json.loads((labelled_dataset / RETURNS_META_FILE).read_text())
    rd = ReturnDefinition.from_dict(record["definition"])
    ep, t = np.asarray(frames["episode_index"]), np.asarray(frames["frame_index"])
    ret, raw, rew, succ = (np.asarray(frames[k]).reshape(-1) for k in ("return", "return_raw", "reward", "episode_success"))
    src = _frames(toy_dataset)
    for e in np.unique(ep):
        m = ep == e
        success = bool(np.asarray(src["next.success"])[m].any())
        assert succ[m].all() == success and succ[m].any() == success
        expected_last = 0.0 if success else -rd.c_fail[next(iter(rd.c_fail))]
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


def test_failure_midway_leaves_no_output(toy_dataset, tmp_path, monkeypatch):
    import lerobot.datasets.dataset_tools as tools

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(tools, "recompute_stats", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        label_returns(_cfg(toy_dataset, tmp_path / "out"))
    assert list(tmp_path.iterdir()) == []
