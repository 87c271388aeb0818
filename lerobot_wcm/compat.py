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

`apply_workarounds()` applies 1 and 2; 3 and 4 live in the one function they fix. It runs at the plugin's two entry points, the discovery shim
`lerobot_policy_wcm` (which every LeRobot command imports) and `lerobot_wcm.cli.main`, so no
configuration module has an import-time side effect beyond registering its type.
"""

from __future__ import annotations

import functools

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


def apply_workarounds() -> None:
    """Apply every LeRobot 0.6.1 workaround (idempotent); called by each entry point."""
    keep_wcm_columns()
    register_awr_weighting()
