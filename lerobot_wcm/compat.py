"""Workarounds for LeRobot 0.6.1, each in one place and each pinned by a test (tests/test_compat.py).

1. The preprocessor keeps only observation.*, action, next.*, *_is_pad and a fixed list of
   complementary keys (lerobot/processor/converters.py: _COMPLEMENTARY_KEYS); any other dataset
   column is dropped before `forward`. WCM needs `return`, and the RL recipes need the advantage
   columns, so they are appended to that list when lerobot_wcm is imported.
2. lerobot-train calls `push_model_to_hub(cfg, state_dict=..., dataset_meta=...)` on reward models,
   whose base class accepts only `cfg`: overridden in `WCMRewardModel.push_model_to_hub`.
"""

from __future__ import annotations

from lerobot.processor import converters

from lerobot_wcm.constants import EPISODE_SUCCESS_KEY, RETURN_KEY

EXTRA_COMPLEMENTARY_KEYS = (RETURN_KEY, EPISODE_SUCCESS_KEY, "value", "advantage", "advantage_positive")


def keep_wcm_columns() -> None:
    """Let the WCM columns through LeRobot's batch -> transition conversion (idempotent)."""
    missing = tuple(k for k in EXTRA_COMPLEMENTARY_KEYS if k not in converters._COMPLEMENTARY_KEYS)
    converters._COMPLEMENTARY_KEYS = converters._COMPLEMENTARY_KEYS + missing
