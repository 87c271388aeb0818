"""`lerobot-wcm label-returns`: write a copy of a LeRobotDataset with per-frame returns.

    lerobot-wcm label-returns --dataset.repo_id=user/data [--dataset.root=PATH] \
        [--success_labels=labels.json | --success_column=next.success] \
        [--c_fail=300] [--gamma=1.0] [--normalization=global|task] \
        --output_dir=PATH [--output_repo_id=user/data_returns]

New columns: `return` (normalised to [-1, 1]), `return_raw`, `reward`, `episode_success`. The
definition and its constants go to meta/wcm_returns.json. The input is never modified; the copy is
written to a temporary sibling and renamed into place only when complete.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_wcm.constants import (
    EPISODE_SUCCESS_KEY,
    RETURN_KEY,
    RETURN_RAW_KEY,
    RETURNS_META_FILE,
    REWARD_KEY,
    SUCCESS_CANDIDATES,
    SUCCESS_KEY,
)
from lerobot_wcm.data.dataset_io import DatasetSource, check_output_dir, write_modified_copy
from lerobot_wcm.data.hub import HubFlags, publish
from lerobot_wcm.data.returns import check_return_settings, compute_returns

logger = logging.getLogger(__name__)
NEW_COLUMNS = (RETURN_KEY, RETURN_RAW_KEY, REWARD_KEY, EPISODE_SUCCESS_KEY)


@dataclass
class LabelReturnsConfig(HubFlags):
    dataset: DatasetSource
    # Where the labelled copy is written (must not exist).
    output_dir: Path
    # repo_id of the copy; defaults to "<repo_id>_returns".
    output_repo_id: str | None = None
    # JSON file {episode_index: true|false}; overrides any success column.
    success_labels: Path | None = None
    # Per-frame success column (an episode succeeded if any of its frames is true). When neither
    # this nor success_labels is given, the usual names are tried: next.success, is_success, ...
    success_column: str | None = None
    # Failure penalty C_fail; None uses the longest episode of each task.
    c_fail: float | None = None
    gamma: float = 1.0
    # "global": one min-max over the dataset; "task": one per task.
    normalization: str = "global"


def labels_from_json(path: Path, episodes: list[int]) -> dict[int, bool]:
    raw = json.loads(Path(path).read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{path} must hold a JSON object {{episode_index: true|false}}.")
    labels: dict[int, bool] = {}
    for key, value in raw.items():
        try:
            ep = int(key)
        except ValueError:
            raise ValueError(
                f"{path}: key {key!r} is not an episode index. Keys must be the integer episode indices, "
                'e.g. {"0": true, "1": false}.'
            ) from None
        if ep in labels:
            raise ValueError(f"{path}: episode {ep} is labelled twice (key {key!r}); keep one key per episode.")
        if not isinstance(value, bool):
            raise ValueError(f"{path}: label of episode {key} is {value!r}; labels must be true or false.")
        labels[ep] = value
    unknown = sorted(set(labels) - set(episodes))
    if unknown:
        raise ValueError(
            f"{path} labels episodes {unknown[:10]} that do not exist (the dataset has episodes "
            f"{min(episodes)}..{max(episodes)}). Fix the label file."
        )
    return labels


def labels_from_column(
    column: str, episode_index: np.ndarray, flags: np.ndarray, frame_index: np.ndarray | None = None
) -> dict[int, bool]:
    """Per-episode success from a per-frame flag column: an episode succeeded if any frame is true.

    An episode whose frames are all NaN gets no label (reported as missing by the caller). A NaN
    among values, or a value other than 0/1/true/false, is an error naming the episode: counting
    it as False would silently turn a success into a failure.
    """
    flags = np.asarray(flags)
    if flags.dtype.kind not in "biuf":
        raise ValueError(
            f"Success column {column!r} holds {flags.dtype} values, not per-frame flags. Use a bool or 0/1 "
            "column (--success_column=NAME), or give per-episode labels with --success_labels=FILE.json."
        )
    episode_index = np.asarray(episode_index).reshape(-1)
    labels: dict[int, bool] = {}
    for ep in np.unique(episode_index):
        rows = episode_index == ep
        values = flags[rows].astype(np.float64).reshape(-1)
        nan = np.isnan(values)
        if nan.all():
            continue
        if nan.any():
            frames = np.asarray(frame_index).reshape(-1)[rows] if frame_index is not None else np.arange(rows.sum())
            if len(frames) != len(values):  # a multi-element flag per frame: report element positions
                frames = np.arange(len(values))
            raise ValueError(
                f"Episode {int(ep)}: success column {column!r} is NaN at {int(nan.sum())} of its {len(values)} "
                f"frames (frames {frames[nan][:10].tolist()}). Fill in those frames, or label the episode in a "
                "--success_labels=FILE.json file."
            )
        bad = sorted(set(values[(values != 0.0) & (values != 1.0)].tolist()))
        if bad:
            raise ValueError(
                f"Episode {int(ep)}: success column {column!r} holds {bad[:5]}, which are not success flags "
                "(0/1, true/false). Pick a boolean-like column with --success_column, or give per-episode "
                "labels with --success_labels=FILE.json."
            )
        labels[int(ep)] = bool(values.any())
    return labels


def success_episodes(root: str | Path, repo_id: str | None = None, column: str = SUCCESS_KEY) -> list[int]:
    """The episodes whose success column is true at any frame, sorted: the filtered-BC subset.

    Train on them with `lerobot-train --dataset.episodes="[0,3,7]"` (the list as JSON). Only the
    two columns are read from the parquet files, so no image or video is decoded.
    """
    import pyarrow.parquet as pq
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = Path(root)
    meta = LeRobotDatasetMetadata(repo_id or f"local/{root.name}", root=root)
    if column not in meta.features:
        raise ValueError(
            f"Dataset at {root} has no success column {column!r} (features: {sorted(meta.features)}), so "
            "its successes cannot be selected. Datasets from `lerobot-wcm make-dataset` / `collect-rollouts` "
            f"have {SUCCESS_KEY!r}; for another dataset, pass its per-frame success column as column=NAME."
        )
    # LeRobot's own layout (lerobot.datasets.io_utils.load_nested_dataset): data/chunk-*/file-*.parquet.
    paths = sorted((root / "data").glob("*/*.parquet"))
    tables = [pq.read_table(path, columns=["episode_index", column]) for path in paths]
    if not tables:
        raise ValueError(f"Dataset at {root} has no data files under {root / 'data'}.")
    episode_index = np.concatenate([t.column("episode_index").to_numpy() for t in tables])
    # A [1]-shaped feature is a list column: one row of flags per frame.
    flags = np.concatenate([np.stack(t.column(column).to_numpy(zero_copy_only=False)).reshape(len(t), -1)
                            for t in tables])  # fmt: skip
    labels = labels_from_column(column, episode_index, flags)
    return sorted(e for e, success in labels.items() if success)


def resolve_success_labels(cfg: LabelReturnsConfig, features: dict, hf_dataset, episodes: list[int]) -> tuple[dict[int, bool], str]:
    """Per-episode success and a description of where it came from; a missing label is an error."""
    if cfg.success_labels is not None:
        labels, source = labels_from_json(cfg.success_labels, episodes), f"file:{cfg.success_labels}"
    else:
        column = cfg.success_column or next((c for c in SUCCESS_CANDIDATES if c in features), None)
        if column is None:
            raise ValueError(
                "No success labels: the dataset has none of the columns "
                f"{list(SUCCESS_CANDIDATES)}. Pass --success_labels=FILE.json ({{episode_index: true|false}}) "
                "or --success_column=NAME."
            )
        if column not in features:
            raise ValueError(f"--success_column={column} is not a feature of the dataset ({sorted(features)}).")
        dtype = features[column].get("dtype")
        if dtype not in ("bool", "int8", "int16", "int32", "int64", "uint8", "float16", "float32", "float64"):
            raise ValueError(
                f"Success column {column!r} has dtype {dtype!r}; success must be a per-frame bool or 0/1 column. "
                "Pick another with --success_column=NAME, or give per-episode labels with --success_labels=FILE.json."
            )
        cols = hf_dataset.with_format("numpy")
        flags = np.asarray(cols[column])
        ep_index, frame_index = np.asarray(cols["episode_index"]).reshape(-1), np.asarray(cols["frame_index"]).reshape(-1)
        labels, source = labels_from_column(column, ep_index, flags, frame_index), f"column:{column}"
    missing = sorted(set(episodes) - set(labels))
    if missing:
        raise ValueError(
            f"Episodes {missing[:10]} have no success label ({len(missing)} in all). Labels are never "
            "guessed: add them to the --success_labels file or the success column."
        )
    return labels, source


def label_returns(cfg: LabelReturnsConfig) -> Path:
    """Write the labelled copy and return its path."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # Bad γ, C_fail or normalization is refused before anything is read or written.
    check_return_settings(cfg.gamma, cfg.c_fail, cfg.normalization)
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    check_output_dir(cfg.output_dir, [meta.root])
    if meta.total_episodes == 0:
        raise ValueError(f"Dataset {cfg.dataset.repo_id} at {meta.root} has no episodes; there is nothing to label.")
    present = [c for c in NEW_COLUMNS if c in meta.features]
    if present:
        raise ValueError(
            f"Dataset already has the columns {present}: it is labelled. Train on it directly, or label "
            "the original dataset again."
        )

    dataset = LeRobotDataset(cfg.dataset.repo_id, root=meta.root, revision=cfg.dataset.revision)
    ep_meta = dataset.meta.episodes
    episodes = [int(e) for e in ep_meta["episode_index"]]
    lengths = dict(zip(episodes, (int(n) for n in ep_meta["length"]), strict=True))
    several = {e: list(t) for e, t in zip(episodes, ep_meta["tasks"], strict=True) if len(t) > 1}
    if several:
        first = min(several)
        raise ValueError(
            f"Episodes {sorted(several)[:10]} have several tasks each (episode {first}: {several[first]}). The "
            "return constants (C_fail, min/max) are per task, so each episode needs exactly one: split those "
            "episodes, or give them one task string."
        )
    tasks = {e: (str(t[0]) if len(t) else "") for e, t in zip(episodes, ep_meta["tasks"], strict=True)}
    success, source = resolve_success_labels(cfg, dataset.meta.features, dataset.hf_dataset, episodes)

    labelled, definition = compute_returns(lengths, success, tasks, cfg.gamma, cfg.c_fail, cfg.normalization)

    # modify_features slices each column in the parquet row order, which is hf_dataset's order.
    cols = dataset.hf_dataset.with_format("numpy")
    row_ep = np.asarray(cols["episode_index"]).reshape(-1)
    row_t = np.asarray(cols["frame_index"]).reshape(-1)
    columns = {}
    for name in (RETURN_KEY, RETURN_RAW_KEY, REWARD_KEY):
        columns[name] = np.array([labelled[e][name][t] for e, t in zip(row_ep, row_t, strict=True)], np.float32)
    columns[EPISODE_SUCCESS_KEY] = np.array([success[e] for e in row_ep], dtype=bool)
    scalar = {"shape": [1], "names": None}
    features = {
        RETURN_KEY: (columns[RETURN_KEY], {"dtype": "float32", **scalar}),
        RETURN_RAW_KEY: (columns[RETURN_RAW_KEY], {"dtype": "float32", **scalar}),
        REWARD_KEY: (columns[REWARD_KEY], {"dtype": "float32", **scalar}),
        EPISODE_SUCCESS_KEY: (columns[EPISODE_SUCCESS_KEY], {"dtype": "bool", **scalar}),
    }
    repo_id = cfg.output_repo_id or f"{cfg.dataset.repo_id}_returns"
    record = {
        "definition": definition.to_dict(),
        "source_dataset": cfg.dataset.repo_id,
        "success_source": source,
        "episode_success": {str(e): s for e, s in sorted(success.items())},
    }
    write_modified_copy(dataset, cfg.output_dir, repo_id, add=features, records={RETURNS_META_FILE: record})
    n_success = sum(success.values())
    logger.info("Labelled %d episodes (%d successes) -> %s", len(episodes), n_success, cfg.output_dir)
    out = Path(cfg.output_dir).resolve()
    publish(cfg, out, repo_id)
    return out


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(LabelReturnsConfig, args=argv)
    path = label_returns(cfg)
    print(f"Labelled dataset written to {path}")
