"""RECAP configurations: π0.5 and π0 with an advantage indicator (`recap_pi05`, `recap_pi0`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from lerobot_wcm.constants import POSITIVE_KEY, TRAINING_COLUMNS

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


@dataclass
class RecapFields:
    """The RECAP fields and their checks, shared by the π0.5 and π0 configurations."""

    # Weights loaded at init: a Hub repo id (lerobot/pi05_base, lerobot/pi0_base) or a local folder
    # with model.safetensors. The load is verified: a missing file or a key mismatch is an error.
    base_model: str | None = None
    # Probability that a training sample's indicator is left out, so that the same network also
    # learns the unconditional policy (needed for classifier-free guidance).
    indicator_dropout: float = 0.3
    # Classifier-free guidance at inference: v = v_uncond + cfg_beta * (v_cond - v_uncond).
    # 1 is plain conditioning on "positive", 0 the unconditional policy, > 1 extrapolates.
    cfg_beta: float = 1.0
    # Boolean dataset column with the indicator I_t (written by `lerobot-wcm label-advantages`).
    advantage_key: str = POSITIVE_KEY
    # Tokenizer: a Hub id or a local folder. The stock π processors hard-code the gated
    # google/paligemma-3b-pt-224; a local copy of it works offline.
    tokenizer_name: str = PALIGEMMA_TOKENIZER

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.indicator_dropout < 1.0:
            raise ValueError(
                f"indicator_dropout must be in [0, 1), got {self.indicator_dropout}: it is the probability "
                "of training a sample without its advantage indicator (RECAP uses about 0.3)."
            )
        if not (math.isfinite(self.cfg_beta) and self.cfg_beta >= 0.0):
            raise ValueError(
                f"cfg_beta must be a finite number >= 0, got {self.cfg_beta} (1 = condition on positive)."
            )
        if self.cfg_beta != 1.0 and self.indicator_dropout == 0.0:
            raise ValueError(
                f"cfg_beta={self.cfg_beta} needs the unconditional policy, which indicator_dropout=0 never "
                "trains: set indicator_dropout > 0 (e.g. 0.3) or cfg_beta=1."
            )
        if self.advantage_key not in TRAINING_COLUMNS:
            raise ValueError(
                f"advantage_key {self.advantage_key!r} would be dropped by LeRobot's preprocessor, which "
                f"the plugin lets through only {TRAINING_COLUMNS} besides observation.*, action and next.*; "
                f"use {POSITIVE_KEY!r}, the column `lerobot-wcm label-advantages` writes."
            )
        if self.base_model is not None and not self.base_model.strip():
            raise ValueError("base_model is empty: give a Hub repo id or a local folder, or leave it unset.")


@PreTrainedConfig.register_subclass("recap_pi05")
@dataclass
class RecapPI05Config(RecapFields, PI05Config):
    """π0.5 trained with RECAP: the advantage indicator is part of its prompt."""


@PreTrainedConfig.register_subclass("recap_pi0")
@dataclass
class RecapPI0Config(RecapFields, PI0Config):
    """π0 trained with RECAP: the advantage indicator is part of its prompt."""
