"""Workarounds for LeRobot 0.6.1, each in one place and each pinned by a test (tests/test_compat.py).

1. The preprocessor keeps only observation.*, action, next.*, *_is_pad and a fixed list of
   complementary keys (lerobot/processor/converters.py: _COMPLEMENTARY_KEYS); any other dataset
   column is dropped before `forward`. WCM needs `return`, and the RL recipes need the advantage
   columns, so `constants.TRAINING_COLUMNS` are appended to that list.
2. LeRobot's sample-weighting factory (lerobot/utils/sample_weighting.py: make_sample_weighter)
   knows only `rabc` and `uniform`. `register_awr_weighting` wraps it so that
   `--sample_weighting.type=awr` builds `lerobot_wcm.rl.awr.AWRWeighter`; lerobot-train imports the
   factory inside `train()`, after plugin discovery, so it sees the wrapped one.
3. lerobot-train calls `push_model_to_hub(cfg, state_dict=..., dataset_meta=...)` on reward models,
   whose base class accepts only `cfg`: overridden in `WCMRewardModel.push_model_to_hub`.
4. On `--resume=true`, lerobot-train gives a reward model's processor factory no `dataset_stats`
   (only `dataset_meta`): `make_wcm_pre_post_processors` takes the stats from the metadata.
5. Speed, not behaviour: `DatasetReader._query_hf_dataset` reads each delta-timestamp window (the
   action chunk, WCM's K frames) through `hf_dataset[key]`, a `datasets.Column` whose constructor
   deep-copies the dataset's features three times (datasets 4.x). On a state-only MetaWorld buffer
   that was two thirds of a lerobot-train step. LeRobot's reader sets a custom (torch) transform, under
   which the Column indexes `hf_dataset[indices][key]` anyway (datasets/arrow_dataset.py:
   Column.__getitem__). `read_windows_directly` reads the same rows of a single-column view of the
   dataset (made once per column), so the transform converts that column alone: the same tensors,
   without the copies or the other columns' conversion.

`apply_workarounds()` applies 1, 2 and 5; 3 and 4 live in the one function they fix. It runs at the plugin's two entry points, the discovery shim
`lerobot_policy_wcm` (which every LeRobot command imports) and `lerobot_wcm.cli.main`, so no
configuration module has an import-time side effect beyond registering its type.
"""

from __future__ import annotations

import functools

import torch
from lerobot.datasets import dataset_reader
from lerobot.processor import converters
from lerobot.utils import sample_weighting

from lerobot_wcm.constants import TRAINING_COLUMNS


def keep_wcm_columns() -> None:
    """Let the WCM columns through LeRobot's batch -> transition conversion (idempotent)."""
    missing = tuple(k for k in TRAINING_COLUMNS if k not in converters._COMPLEMENTARY_KEYS)
    converters._COMPLEMENTARY_KEYS = converters._COMPLEMENTARY_KEYS + missing


def register_awr_weighting() -> None:
    """Add the `awr` type to LeRobot's sample-weighting factory (idempotent)."""
    stock = sample_weighting.make_sample_weighter
    if getattr(stock, "_wcm_awr", False):
        return

    @functools.wraps(stock)
    def make_sample_weighter(config, policy, device, dataset_root=None, dataset_repo_id=None):
        if config is not None and config.type == "awr":
            from lerobot_wcm.rl.awr import make_awr_weighter

            return make_awr_weighter(config, policy, device, dataset_root, dataset_repo_id)
        return stock(config, policy, device, dataset_root=dataset_root, dataset_repo_id=dataset_repo_id)

    make_sample_weighter._wcm_awr = True
    sample_weighting.make_sample_weighter = make_sample_weighter


def read_windows_directly() -> None:
    """Query delta-timestamp windows without building a `datasets.Column` (idempotent)."""
    stock = dataset_reader.DatasetReader._query_hf_dataset
    if getattr(stock, "_wcm_direct", False):
        return

    @functools.wraps(stock)
    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        hf = self.hf_dataset
        if hf._format_type != "custom":  # not the reader's own transform: LeRobot's path
            return stock(self, query_indices)
        # One single-column view per column, made on first use: the transform then converts the
        # window's column alone, not every column of its rows (18 on a labelled buffer).
        cached = getattr(self, "_wcm_column_views", None)
        if cached is None or cached[0] is not hf:  # the reader loaded another hf_dataset
            cached = self._wcm_column_views = (hf, {})
        views, to_relative = cached[1], self._absolute_to_relative_idx
        result = {}
        for key, q_idx in query_indices.items():
            if key in self._meta.video_keys:
                continue
            if key not in views:
                views[key] = hf.select_columns([key])
            rows = q_idx if to_relative is None else [to_relative[i] for i in q_idx]
            result[key] = torch.stack(views[key][rows][key])
        return result

    _query_hf_dataset._wcm_direct = True
    dataset_reader.DatasetReader._query_hf_dataset = _query_hf_dataset


def apply_workarounds() -> None:
    """Apply every LeRobot 0.6.1 workaround (idempotent); called by each entry point."""
    keep_wcm_columns()
    register_awr_weighting()
    read_windows_directly()
