"""RECAP processors: the stock π0.5 / π0 pipelines with the advantage indicator put into the prompt.

The preprocessor has no training or inference mode: it cannot know which one it serves, since
lerobot-train, lerobot-eval and user code all call it before, and apart from, the policy. So every
batch gets the prompts of both uses, and the policy method that consumes the batch picks:

- `observation.language.tokens`: "Advantage: positive" after the task, what sampling
  (`select_action`, `predict_action_chunk`) conditions on;
- `observation.language.unconditional_tokens`: the prompt without indicator, for classifier-free
  guidance (`cfg_beta != 1`);
- `observation.language.training_tokens`, only when the batch has the boolean
  `advantage_positive` column: "Advantage: positive" or "Advantage: negative" from that column, or,
  with probability `indicator_dropout`, no indicator. The loss (`forward`) trains on these.

So a dataset batch (which carries `action`, and maybe no advantage column) is still an inference
input for `select_action`, and a training batch is a training input for `forward` even while
lerobot-train's validation pass has the policy in eval().
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_LANGUAGE

from lerobot_wcm.constants import POSITIVE_KEY

if TYPE_CHECKING:
    from lerobot_wcm.rl.recap.configuration_recap import RecapPI0Config, RecapPI05Config

POSITIVE, NEGATIVE = "Advantage: positive", "Advantage: negative"
# The indicator follows the task: "reach the red target, Advantage: positive".
SEPARATOR = ", "
UNCONDITIONAL_TOKENS = f"{OBS_LANGUAGE}.unconditional_tokens"
UNCONDITIONAL_ATTENTION_MASK = f"{OBS_LANGUAGE}.unconditional_attention_mask"
TRAINING_TOKENS = f"{OBS_LANGUAGE}.training_tokens"
TRAINING_ATTENTION_MASK = f"{OBS_LANGUAGE}.training_attention_mask"
# Complementary data from the indicator step to the tokenizer (and out into the batch): per sample,
# True / False for the dataset's label, None where the indicator was dropped out.
TRAINING_INDICATOR_KEY = "recap_training_indicator"

Pipelines = tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]


def with_indicator(task: str, positive: bool) -> str:
    """The task text conditioned on the indicator."""
    return f"{task.strip()}{SEPARATOR}{POSITIVE if positive else NEGATIVE}"


def _replace_positive_indicator(prompt: str, replacement: str) -> str:
    head, found, tail = prompt.rpartition(SEPARATOR + POSITIVE)
    if not found:
        raise ValueError(
            f"Prompt {prompt!r} has no {POSITIVE!r}: the recap_advantage_indicator step must run before "
            "the tokenizer (build the pipeline with make_recap_pi05/pi0_pre_post_processors)."
        )
    return head + replacement + tail


def without_positive_indicator(prompt: str) -> str:
    """The formatted prompt with its (last) positive indicator removed.

    The π formatters after the indicator step only add text around the task and never change the
    indicator itself, so this equals the formatted prompt of the indicator-free task: exactly what
    the dropped-out training samples look like (pinned by tests/test_recap.py).
    """
    return _replace_positive_indicator(prompt, "")


def training_prompt(prompt: str, indicator: bool | None) -> str:
    """The formatted positive prompt turned into a training prompt: kept for True, made negative for
    False, without indicator for None (dropped out). As for `without_positive_indicator`, this equals
    formatting the training task text itself."""
    if indicator is None:
        return without_positive_indicator(prompt)
    return prompt if indicator else _replace_positive_indicator(prompt, SEPARATOR + NEGATIVE)


@ProcessorStepRegistry.register("recap_advantage_indicator")
@dataclass
class AdvantageIndicatorStep(ProcessorStep):
    """Puts the positive indicator into the task text, before any formatting or tokenisation, and,
    for a batch with the advantage column, the per-sample training indicator (label or dropped out)
    under `TRAINING_INDICATOR_KEY`, from which the tokenizer builds the training prompts."""

    indicator_dropout: float = 0.3
    advantage_key: str = POSITIVE_KEY
    task_key: str = "task"
    # Seed of the dropout draws; None draws from torch's global RNG, which lerobot-train seeds.
    seed: int | None = None
    _generator: torch.Generator | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.seed is not None:
            self._generator = torch.Generator().manual_seed(self.seed)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        if data.get(self.task_key) is None:
            raise ValueError(f"RECAP needs the task text, but the batch has no {self.task_key!r}.")
        tasks = [data[self.task_key]] if isinstance(data[self.task_key], str) else list(data[self.task_key])
        new = {**data, self.task_key: [with_indicator(task, True) for task in tasks]}
        # Without the column the batch can only be sampled from (an env or robot observation, or
        # offline evaluation on an unlabelled dataset); the loss then asks for the column.
        if self.advantage_key in data:
            new[TRAINING_INDICATOR_KEY] = self._training_indicators(len(tasks), data[self.advantage_key])
        transition = transition.copy()
        transition[TransitionKey.COMPLEMENTARY_DATA] = new
        return transition

    def _training_indicators(self, n: int, labels: Any) -> list[bool | None]:
        positive = torch.as_tensor(labels).reshape(-1).bool().tolist()
        if len(positive) != n:
            raise ValueError(f"{n} tasks but {len(positive)} {self.advantage_key!r} values.")
        dropped = (torch.rand(n, generator=self._generator) < self.indicator_dropout).tolist()
        # A dropped-out sample is trained on the task without indicator, stripped like the
        # conditioned one, so that the unconditional prompt of CFG matches it exactly.
        return [None if drop else pos for pos, drop in zip(positive, dropped, strict=True)]

    def get_config(self) -> dict[str, Any]:
        return {
            "indicator_dropout": self.indicator_dropout,
            "advantage_key": self.advantage_key,
            "task_key": self.task_key,
            "seed": self.seed,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register("recap_tokenizer")
@dataclass
class RecapTokenizerStep(TokenizerProcessorStep):
    """LeRobot's tokenizer step on the positive prompt; it also tokenises the unconditional prompt
    and, where the indicator step left training indicators, the training prompts."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        observation = super().observation(observation)
        prompts = self.get_task(self.transition)
        self._add_tokens(observation, UNCONDITIONAL_TOKENS, UNCONDITIONAL_ATTENTION_MASK,
                         [without_positive_indicator(p) for p in prompts])  # fmt: skip
        data = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        indicators = data.get(TRAINING_INDICATOR_KEY)
        if indicators is not None:
            training = [training_prompt(p, i) for p, i in zip(prompts, indicators, strict=True)]
            self._add_tokens(observation, TRAINING_TOKENS, TRAINING_ATTENTION_MASK, training)
        return observation

    def _add_tokens(
        self, observation: dict[str, Any], tokens_key: str, mask_key: str, texts: list[str]
    ) -> None:
        tokens = self._tokenize_text(texts)
        device = self._detect_device(self.transition)
        observation[tokens_key] = tokens["input_ids"].to(device)
        observation[mask_key] = tokens["attention_mask"].to(device, dtype=torch.bool)


@contextmanager
def _recap_tokenizer_in(factory_module: ModuleType, tokenizer_name: str) -> Iterator[None]:
    """Let a stock factory build RecapTokenizerStep with the configured tokenizer.

    The stock factories build TokenizerProcessorStep(tokenizer_name="google/paligemma-3b-pt-224")
    eagerly (a gated download), so the class they look up in their module is swapped while they run.
    """
    stock = factory_module.TokenizerProcessorStep

    def build(**kwargs: Any) -> RecapTokenizerStep:
        return RecapTokenizerStep(**{**kwargs, "tokenizer_name": tokenizer_name})

    factory_module.TokenizerProcessorStep = build
    try:
        yield
    finally:
        factory_module.TokenizerProcessorStep = stock


def _make_recap_processors(
    factory_module: ModuleType,
    factory_name: str,
    config: RecapPI05Config | RecapPI0Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None,
) -> Pipelines:
    with _recap_tokenizer_in(factory_module, config.tokenizer_name):
        preprocessor, postprocessor = getattr(factory_module, factory_name)(config, dataset_stats)
    steps = list(preprocessor.steps)
    kinds = [type(step) for step in steps]
    if kinds.count(RecapTokenizerStep) != 1 or AddBatchDimensionProcessorStep not in kinds:
        raise RuntimeError(
            f"{factory_module.__name__}.{factory_name} no longer builds one TokenizerProcessorStep after "
            f"an AddBatchDimensionProcessorStep (steps: {[k.__name__ for k in kinds]}); "
            "lerobot_wcm/rl/recap/processor_recap.py must be updated for this LeRobot version."
        )
    # Right after batching, the task is a list and no formatter (π0.5's "Task: ..., State: ...",
    # π0's trailing newline) has run yet.
    indicator = AdvantageIndicatorStep(
        indicator_dropout=config.indicator_dropout, advantage_key=config.advantage_key
    )
    steps.insert(kinds.index(AddBatchDimensionProcessorStep) + 1, indicator)
    return make_policy_processor_pipelines(input_steps=steps, output_steps=list(postprocessor.steps))


def make_recap_pi05_pre_post_processors(
    config: RecapPI05Config, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> Pipelines:
    """The stock π0.5 processors with the RECAP indicator step and tokenizer."""
    from lerobot.policies.pi05 import processor_pi05

    return _make_recap_processors(processor_pi05, "make_pi05_pre_post_processors", config, dataset_stats)


def make_recap_pi0_pre_post_processors(
    config: RecapPI0Config, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> Pipelines:
    """The stock π0 processors with the RECAP indicator step and tokenizer."""
    from lerobot.policies.pi0 import processor_pi0

    return _make_recap_processors(processor_pi0, "make_pi0_pre_post_processors", config, dataset_stats)
