"""`recap_act`: ACT conditioned on the RECAP advantage indicator, a CPU-sized RECAP policy.

Every `--policy.*` flag of ACT works, plus RECAP's `indicator_dropout`, `cfg_beta` and
`advantage_key` (checked by `RecapFields`). ACT has no language model, so the π-only fields
`base_model` and `tokenizer_name` must stay unset.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.act.configuration_act import ACTConfig

from lerobot_wcm.rl.recap.configuration_recap import RecapFields


@PreTrainedConfig.register_subclass("recap_act")
@dataclass
class RecapACTConfig(RecapFields, ACTConfig):
    """ACT with a learned indicator token (negative, positive, unconditional) in its encoder input."""

    # Redefined without the PaliGemma default, so that an ACT config does not name a tokenizer.
    tokenizer_name: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        # The fields exist because RecapFields serves the π policies too; for ACT they would be
        # silently ignored, so a value is refused instead.
        hints = {
            "base_model": (
                "start from ImageNet backbone weights with --policy.pretrained_backbone_weights, or "
                "from a saved recap_act with --policy.path"
            ),
            "tokenizer_name": "the indicator is a learned embedding, not text",
        }
        for name, hint in hints.items():
            if getattr(self, name) is not None:
                raise ValueError(f"recap_act has no language model, so {name} must be unset: {hint}.")
