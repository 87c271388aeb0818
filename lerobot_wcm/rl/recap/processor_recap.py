"""RECAP processors: the stock π0.5 / π0 pipelines with the advantage indicator put into the prompt.

Training batches get "Advantage: positive" or "Advantage: negative" after the task (from the
boolean `advantage_positive` column), or, with probability `indicator_dropout`, no indicator.
Inference inputs are conditioned on positive, and the tokenizer also emits the tokens of the
unconditional prompt, which classifier-free guidance (`cfg_beta != 1`) needs.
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

Pipelines = tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]


def with_indicator(task: str, positive: bool) -> str:
    """The task text conditioned on the indicator."""
    return f"{task.strip()}{SEPARATOR}{POSITIVE if positive else NEGATIVE}"


def without_positive_indicator(prompt: str) -> str:
    """The formatted prompt with its (last) positive indicator removed.

    The π formatters after the indicator step only add text around the task and never change the
    indicator itself, so this equals the formatted prompt of the indicator-free task: exactly what
    the dropped-out training samples looked like (pinned by tests/test_recap.py).
    """
    head, found, tail = prompt.rpartition(SEPARATOR + POSITIVE)
    if not found:
        raise ValueError(
            f"Prompt {prompt!r} has no {POSITIVE!r}: the recap_advantage_indicator step must run before "
            "the tokenizer (build the pipeline with make_recap_pi05/pi0_pre_post_processors)."
        )
    return head + tail


def is_inference(transition: EnvTransition) -> bool:
    """Training batches carry the action target; observations from a robot or an env do not."""
    return transition.get(TransitionKey.ACTION) is None


@ProcessorStepRegistry.register("recap_advantage_indicator")
@dataclass
class AdvantageIndicatorStep(ProcessorStep):
    """Puts the advantage indicator into the task text, before any formatting or tokenisation."""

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
        if is_inference(transition):
            prompts = [with_indicator(task, True) for task in tasks]
        else:
            prompts = self._training_prompts(tasks, data)
        transition = transition.copy()
        transition[TransitionKey.COMPLEMENTARY_DATA] = {**data, self.task_key: prompts}
        return transition

    def _training_prompts(self, tasks: list[str], data: dict[str, Any]) -> list[str]:
        if self.advantage_key not in data:
            raise KeyError(
                f"RECAP training needs the boolean column {self.advantage_key!r}, which this batch lacks: "
                "label the dataset with `lerobot-wcm label-advantages` and train on the labelled copy."
            )
        positive = torch.as_tensor(data[self.advantage_key]).reshape(-1).bool().tolist()
        if len(positive) != len(tasks):
            raise ValueError(f"{len(tasks)} tasks but {len(positive)} {self.advantage_key!r} values.")
        dropped = (torch.rand(len(tasks), generator=self._generator) < self.indicator_dropout).tolist()
        # The dropped-out task is stripped like the conditioned one, so that at inference the
        # unconditional prompt (the conditioned one minus its indicator) matches it exactly.
        return [
            task.strip() if drop else with_indicator(task, pos)
            for task, pos, drop in zip(tasks, positive, dropped, strict=True)
        ]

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
    """LeRobot's tokenizer step; at inference it also tokenises the unconditional prompt."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        observation = super().observation(observation)
        if not is_inference(self.transition):
            return observation
        unconditional = [without_positive_indicator(p) for p in self.get_task(self.transition)]
        tokens = self._tokenize_text(unconditional)
        device = self._detect_device(self.transition)
        observation[UNCONDITIONAL_TOKENS] = tokens["input_ids"].to(device)
        observation[UNCONDITIONAL_ATTENTION_MASK] = tokens["attention_mask"].to(device, dtype=torch.bool)
        return observation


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
