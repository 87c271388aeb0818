"""RECAP for π0.5 and π0: the indicator step, classifier-free guidance, verified loading, lerobot-train."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.lerobot_types import TransitionKey
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from safetensors.torch import load_file, save_file
from tiny_models import TINY_PI_FLAGS

from lerobot_wcm.rl.recap.configuration_recap import RecapPI0Config, RecapPI05Config
from lerobot_wcm.rl.recap.modeling_recap import (
    RecapPI0Policy,
    RecapPI05Policy,
    RecapPolicyMixin,
    guided_denoising,
)
from lerobot_wcm.rl.recap.processor_recap import (
    TRAINING_ATTENTION_MASK,
    TRAINING_INDICATOR_KEY,
    TRAINING_TOKENS,
    UNCONDITIONAL_ATTENTION_MASK,
    UNCONDITIONAL_TOKENS,
    AdvantageIndicatorStep,
    make_recap_pi0_pre_post_processors,
    make_recap_pi05_pre_post_processors,
    training_prompt,
    without_positive_indicator,
)

TESTS = Path(__file__).parent
CAMERA = "observation.images.top"
TASK = "reach the red target"
VARIANTS = {
    "recap_pi05": (RecapPI05Config, RecapPI05Policy, make_recap_pi05_pre_post_processors),
    "recap_pi0": (RecapPI0Config, RecapPI0Policy, make_recap_pi0_pre_post_processors),
}


def transition(tasks: list[str], positive: list[bool] | None, training: bool = True) -> dict:
    data = {"task": tasks, **({"advantage_positive": torch.tensor(positive)} if positive is not None else {})}
    return {
        TransitionKey.OBSERVATION: {},
        TransitionKey.ACTION: torch.zeros(len(tasks), 2) if training else None,
        TransitionKey.COMPLEMENTARY_DATA: data,
    }


def prompts(step: AdvantageIndicatorStep, tr: dict) -> list[str]:
    """The training prompts the step's output leads to (no formatter runs in between here)."""
    data = step(tr)[TransitionKey.COMPLEMENTARY_DATA]
    return [training_prompt(p, i) for p, i in zip(data["task"], data[TRAINING_INDICATOR_KEY], strict=True)]


def sampled_prompts(step: AdvantageIndicatorStep, tr: dict) -> list[str]:
    """The prompts sampling conditions on."""
    return step(tr)[TransitionKey.COMPLEMENTARY_DATA]["task"]


# --- The indicator step ---------------------------------------------------------------------


def test_indicator_text_in_training_and_inference():
    step = AdvantageIndicatorStep(indicator_dropout=0.0)
    assert prompts(step, transition([TASK, " open drawer \n"], [True, False])) == [
        "reach the red target, Advantage: positive",
        "open drawer, Advantage: negative",
    ]
    # A dropped-out task is stripped like a conditioned one (the unconditional prompt relies on it).
    always_dropped = AdvantageIndicatorStep(indicator_dropout=1.0)
    assert prompts(always_dropped, transition([" open drawer \n"], [True])) == ["open drawer"]
    # Sampling is always conditioned on positive, whatever the labels, the dropout or the action.
    assert sampled_prompts(always_dropped, transition([TASK, TASK], [True, False])) == [
        "reach the red target, Advantage: positive"
    ] * 2
    inference = transition([TASK], None, training=False)
    assert sampled_prompts(step, inference) == ["reach the red target, Advantage: positive"]
    assert TRAINING_INDICATOR_KEY not in step(inference)[TransitionKey.COMPLEMENTARY_DATA]


def test_dataset_batch_without_advantages_is_an_inference_input():
    """Offline evaluation: a dataset batch carries `action` but no advantage column. It gets the
    positive prompt and no training prompt, where it used to get a KeyError (or, with the column,
    dropped-out and dataset-labelled prompts)."""
    step = AdvantageIndicatorStep(indicator_dropout=1.0, seed=0)
    out = step(transition([TASK, "open drawer"], None, training=True))
    data = out[TransitionKey.COMPLEMENTARY_DATA]
    assert data["task"] == [f"{TASK}, Advantage: positive", "open drawer, Advantage: positive"]
    assert TRAINING_INDICATOR_KEY not in data


def test_indicator_dropout_follows_the_seeded_draws():
    n, p = 4000, 0.3
    positive = (torch.arange(n) % 2 == 0).tolist()
    out = prompts(AdvantageIndicatorStep(indicator_dropout=p, seed=7), transition([TASK] * n, positive))
    dropped = torch.rand(n, generator=torch.Generator().manual_seed(7)) < p
    expected = [
        TASK if d else f"{TASK}, Advantage: {'positive' if pos else 'negative'}"
        for d, pos in zip(dropped.tolist(), positive, strict=True)
    ]
    assert out == expected
    assert abs(sum(o == TASK for o in out) / n - p) < 0.03
    # The same seed gives the same draws; another seed does not.
    again = prompts(AdvantageIndicatorStep(indicator_dropout=p, seed=7), transition([TASK] * n, positive))
    other = prompts(AdvantageIndicatorStep(indicator_dropout=p, seed=8), transition([TASK] * n, positive))
    assert again == out and other != out


def test_indicator_errors_name_the_fix():
    with pytest.raises(ValueError, match="1 tasks but 2"):
        AdvantageIndicatorStep()(transition([TASK], [True, False]))
    with pytest.raises(ValueError, match="recap_advantage_indicator step must run before"):
        without_positive_indicator("Task: reach the red target;\nAction: ")
    assert without_positive_indicator("Task: a, Advantage: positive, State: 1;\n") == "Task: a, State: 1;\n"
    assert training_prompt("Task: a, Advantage: positive, State: 1;\n", False) == "Task: a, Advantage: negative, State: 1;\n"


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"indicator_dropout": 1.0}, "indicator_dropout must be in"),
        ({"cfg_beta": -0.5}, "cfg_beta must be"),
        ({"cfg_beta": 2.0, "indicator_dropout": 0.0}, "set indicator_dropout > 0"),
        ({"advantage_key": "my_advantage"}, "would be dropped by LeRobot's preprocessor"),
        ({"base_model": " "}, "base_model is empty"),
    ],
)
def test_config_validation(fields, message):
    for config_cls in (RecapPI05Config, RecapPI0Config):
        with pytest.raises(ValueError, match=message):
            config_cls(**fields)


def test_configs_are_registered_and_keep_the_column():
    from lerobot.configs import PreTrainedConfig
    from lerobot.processor import converters

    assert PreTrainedConfig.get_choice_class("recap_pi05") is RecapPI05Config
    assert PreTrainedConfig.get_choice_class("recap_pi0") is RecapPI0Config
    assert "advantage_positive" in converters._COMPLEMENTARY_KEYS


# --- Classifier-free guidance on a toy flow model ----------------------------------------------


class ToyFlow(torch.nn.Module):
    """v(x, t | prefix) = prefix + 0.5 x t, sampled with the stock Euler loop as π's sample_actions."""

    def denoise_step(self, *, prefix: torch.Tensor, x_t: torch.Tensor, timestep: torch.Tensor):
        return prefix[:, None] + 0.5 * x_t * timestep[:, None, None]

    def sample_actions(self, prefix: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return euler_integrate(lambda x, t: self.denoise_step(prefix=prefix, x_t=x, timestep=t), noise, 5)


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_cfg_combination_on_a_toy_model(beta):
    toy, noise = ToyFlow(), torch.randn(3, 4, 2)
    cond, uncond = torch.randn(3, 2), torch.randn(3, 2)
    with guided_denoising(toy, beta):
        guided = toy.sample_actions(torch.cat([cond, uncond]), noise)
    # The velocity is affine in the prefix, so guidance equals the plain model on the guided prefix:
    # β = 1 is the conditional, β = 0 the unconditional, β = 2 the extrapolation 2·cond − uncond.
    expected = toy.sample_actions(uncond + beta * (cond - uncond), noise)
    torch.testing.assert_close(guided, expected, rtol=0, atol=1e-6)
    assert "denoise_step" not in vars(toy)  # the stock method is back


# --- Tiny π0.5 / π0 ----------------------------------------------------------------------------


def tiny_config(policy_type: str, tokenizer: Path, **fields):
    features = {
        CAMERA: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (2,)),
    }
    return VARIANTS[policy_type][0](
        **TINY_PI_FLAGS, tokenizer_name=str(tokenizer), input_features=features,
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (2,))}, **fields,
    )


STATS = {
    key: {
        "mean": torch.zeros(2), "std": torch.ones(2), "min": -torch.ones(2), "max": torch.ones(2),
        "q01": -torch.ones(2), "q99": torch.ones(2),
    }
    for key in (OBS_STATE, ACTION)
}


def observation(bsize: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        CAMERA: torch.rand(bsize, 3, 32, 32, generator=g),
        OBS_STATE: torch.rand(bsize, 2, generator=g) * 2 - 1,
        "task": [TASK] * bsize,
    }


@pytest.mark.parametrize("policy_type", list(VARIANTS))
def test_unconditional_prompt_matches_dropped_training_samples(tiny_pi, tokenizer, policy_type):
    pre, _ = VARIANTS[policy_type][2](tiny_config(policy_type, tokenizer), STATS)
    indicator = next(s for s in pre.steps if isinstance(s, AdvantageIndicatorStep))
    obs = observation(2)
    inference = pre(dict(obs))
    training = {**obs, ACTION: torch.zeros(2, 4, 2), "advantage_positive": torch.tensor([True, True])}
    indicator.indicator_dropout = 0.0
    positive = pre(dict(training))
    indicator.indicator_dropout = 1.0  # every sample dropped
    dropped = pre(dict(training))
    assert torch.equal(inference[OBS_LANGUAGE_TOKENS], positive[TRAINING_TOKENS])
    assert torch.equal(inference[UNCONDITIONAL_TOKENS], dropped[TRAINING_TOKENS])
    assert torch.equal(inference[UNCONDITIONAL_ATTENTION_MASK], dropped[TRAINING_ATTENTION_MASK])
    assert not torch.equal(inference[OBS_LANGUAGE_TOKENS], inference[UNCONDITIONAL_TOKENS])
    assert TRAINING_TOKENS not in inference  # no labels, no training prompt
    # Sampling conditions on positive whatever the batch's labels and dropout.
    for batch in (positive, dropped):
        assert torch.equal(batch[OBS_LANGUAGE_TOKENS], inference[OBS_LANGUAGE_TOKENS])
        assert torch.equal(batch[UNCONDITIONAL_TOKENS], inference[UNCONDITIONAL_TOKENS])


def decoded(tokenizer: Path, tokens: torch.Tensor, mask: torch.Tensor) -> list[str]:
    from transformers import PreTrainedTokenizerFast

    tok = PreTrainedTokenizerFast.from_pretrained(tokenizer)
    return [tok.decode(row[m]) for row, m in zip(tokens, mask, strict=True)]


@pytest.mark.parametrize("policy_type", list(VARIANTS))
def test_offline_dataset_batches_sample_on_positive_and_train_on_labels(tiny_pi, tokenizer, policy_type):
    """Bug 9 (review M5): a dataset batch carries `action`, which used to make it a training batch:
    dropped-out and dataset-labelled prompts for select_action, or a KeyError without the advantage
    column. Now sampling always uses the positive prompt and only the loss uses the labels."""
    config = tiny_config(policy_type, tokenizer, indicator_dropout=0.5)
    pre, _ = VARIANTS[policy_type][2](config, STATS)
    torch.manual_seed(0)
    policy = VARIANTS[policy_type][1](config).eval()
    obs, action = observation(6), torch.rand(6, 4, 2, generator=torch.Generator().manual_seed(2))
    env = pre(dict(obs))
    offline = pre({**obs, ACTION: action})  # no advantage column: an offline evaluation batch
    assert offline["task"] == env["task"] and all(t.count("Advantage: positive") == 1 for t in env["task"])
    for key in (OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK, UNCONDITIONAL_TOKENS):
        assert torch.equal(offline[key], env[key]), key
    assert TRAINING_TOKENS not in offline
    policy.reset()
    torch.manual_seed(1)
    from_env = policy.select_action(env)
    policy.reset()
    torch.manual_seed(1)
    torch.testing.assert_close(policy.select_action(offline), from_env, rtol=0, atol=0)
    with pytest.raises(KeyError, match="label-advantages"):
        policy.forward(offline)

    # With the column: the same sampling prompt; the training prompts follow the labels and dropout.
    labels = torch.tensor([True, False] * 3)
    torch.manual_seed(1)  # the dropout draws come from torch's global RNG, as in lerobot-train
    labelled = pre({**obs, ACTION: action, "advantage_positive": labels})
    assert torch.equal(labelled[OBS_LANGUAGE_TOKENS], env[OBS_LANGUAGE_TOKENS])
    indicators = labelled[TRAINING_INDICATOR_KEY]
    assert all(i is None or i == label for i, label in zip(indicators, labels.tolist(), strict=True))
    assert None in indicators and True in indicators and False in indicators  # seed 1 gives every case
    texts = decoded(tokenizer, labelled[TRAINING_TOKENS], labelled[TRAINING_ATTENTION_MASK])
    positive = decoded(tokenizer, env[OBS_LANGUAGE_TOKENS], env[OBS_LANGUAGE_ATTENTION_MASK])
    for text, pos, indicator in zip(texts, positive, indicators, strict=True):
        replacement = {True: ", Advantage: positive", False: ", Advantage: negative", None: ""}[indicator]
        assert text == pos.replace(", Advantage: positive", replacement)

    # The loss trains on the training prompts, also in eval() (lerobot-train's validation pass):
    # per sample it equals the stock loss on them, and differs from the one on the positive prompt
    # exactly where the training prompt is not the positive one.
    def loss(batch: dict, stock: bool = False) -> torch.Tensor:
        torch.manual_seed(4)  # the same noise and time for every call
        forward = super(RecapPolicyMixin, policy).forward if stock else policy.forward  # stock: PI05/PI0Policy's
        return forward(batch, reduction="none")[0].detach()

    ours = loss(labelled)
    on_training = {**labelled, OBS_LANGUAGE_TOKENS: labelled[TRAINING_TOKENS],
                   OBS_LANGUAGE_ATTENTION_MASK: labelled[TRAINING_ATTENTION_MASK]}  # fmt: skip
    torch.testing.assert_close(ours, loss(on_training, stock=True), rtol=0, atol=1e-6)
    same = torch.isclose(ours, loss(labelled, stock=True), rtol=0, atol=1e-6)
    assert same.tolist() == [i is True for i in indicators]


@pytest.mark.parametrize("policy_type", list(VARIANTS))
def test_guidance_on_tiny_policy(tiny_pi, tokenizer, policy_type):
    config = tiny_config(policy_type, tokenizer)
    pre, _ = VARIANTS[policy_type][2](config, STATS)
    torch.manual_seed(0)
    policy = VARIANTS[policy_type][1](config).eval()
    batch = pre(observation(3))

    def plain(tokens: str, mask: str) -> torch.Tensor:
        torch.manual_seed(1)  # the same noise for every sample
        swapped = {**batch, OBS_LANGUAGE_TOKENS: batch[tokens], OBS_LANGUAGE_ATTENTION_MASK: batch[mask]}
        return policy.predict_action_chunk(swapped)

    def guided(beta: float) -> torch.Tensor:
        torch.manual_seed(1)
        return policy.guided_action_chunk(batch, beta)

    conditional = plain(OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK)
    unconditional = plain(UNCONDITIONAL_TOKENS, UNCONDITIONAL_ATTENTION_MASK)
    assert conditional.shape == (3, 4, 2)
    assert not torch.allclose(conditional, unconditional, atol=1e-4)
    # The doubled batch: β = 1 reproduces the conditional policy, β = 0 the unconditional one.
    torch.testing.assert_close(guided(1.0), conditional, rtol=0, atol=1e-5)
    torch.testing.assert_close(guided(0.0), unconditional, rtol=0, atol=1e-5)

    # Guidance itself, from the plain (unguided) sampler alone: with one Euler step from t = 1 the
    # chunk is x_0 = noise − v, so the guided chunk noise − (v_u + β (v_c − v_u)) equals u + β (c − u)
    # of the plain conditional and unconditional chunks c, u of the same noise. The guided run goes
    # through predict_action_chunk, so this also checks that it follows config.cfg_beta.
    noise = torch.randn(3, config.chunk_size, config.max_action_dim, generator=torch.Generator().manual_seed(5))

    def one_step(b: dict) -> torch.Tensor:
        return policy.predict_action_chunk(b, noise=noise.clone(), num_steps=1)

    swap = {OBS_LANGUAGE_TOKENS: batch[UNCONDITIONAL_TOKENS], OBS_LANGUAGE_ATTENTION_MASK: batch[UNCONDITIONAL_ATTENTION_MASK]}
    c, u = one_step(batch), one_step({**batch, **swap})  # cfg_beta = 1: the stock sampler
    for beta in (2.0, 0.5):
        policy.config.cfg_beta = beta
        torch.testing.assert_close(one_step(batch), u + beta * (c - u), rtol=0, atol=1e-5)
    assert not torch.allclose(u + 2.0 * (c - u), c, atol=1e-3)  # β = 2 is not plain conditioning
    del batch[UNCONDITIONAL_TOKENS]
    with pytest.raises(KeyError, match="unconditional prompt"):
        policy.predict_action_chunk(batch)


@pytest.mark.parametrize("policy_type", list(VARIANTS))
def test_per_sample_loss(tiny_pi, tokenizer, policy_type):
    config = tiny_config(policy_type, tokenizer)
    pre, _ = VARIANTS[policy_type][2](config, STATS)
    policy = VARIANTS[policy_type][1](config)
    labels = {ACTION: torch.rand(4, 4, 2), "advantage_positive": torch.tensor([1, 0, 1, 0])}
    batch = pre({**observation(4), **labels})
    torch.manual_seed(0)
    per_sample, _ = policy.forward(batch, reduction="none")
    torch.manual_seed(0)
    mean, _ = policy.forward(batch)
    assert per_sample.shape == (4,) and per_sample.requires_grad
    torch.testing.assert_close(per_sample.mean(), mean)


@pytest.mark.parametrize("policy_type", list(VARIANTS))
def test_base_model_is_loaded_and_verified(tiny_pi, tokenizer, tmp_path, policy_type):
    torch.manual_seed(0)
    base = VARIANTS[policy_type][1](tiny_config(policy_type, tokenizer))
    base.save_pretrained(tmp_path / "base")
    torch.manual_seed(1)  # a different random init, so equal weights prove the load
    policy = VARIANTS[policy_type][1](tiny_config(policy_type, tokenizer, base_model=str(tmp_path / "base")))
    for key, value in base.state_dict().items():
        assert torch.equal(policy.state_dict()[key], value), key

    missing = tmp_path / "no_such_model"
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        VARIANTS[policy_type][1](tiny_config(policy_type, tokenizer, base_model=str(missing)))
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    save_file({"model.something_else.weight": torch.zeros(2)}, str(wrong / "model.safetensors"))
    with pytest.raises(ValueError, match=r"wrong do not match .* missing .* 1 unexpected"):
        VARIANTS[policy_type][1](tiny_config(policy_type, tokenizer, base_model=str(wrong)))


# --- lerobot-train end to end ------------------------------------------------------------------


@pytest.fixture(scope="module")
def advantage_dataset(tmp_path_factory) -> Path:
    """A tiny toy dataset (8 episodes, 96 frames) with advantage_positive and advantage columns."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.data.datagen.toy import ToyGenConfig, generate
    from lerobot_wcm.data.dataset_io import write_modified_copy

    root = tmp_path_factory.mktemp("recap_data")
    cfg = ToyGenConfig(output_dir=root / "toy", repo_id="local/recap_toy", episodes_per_kind=1, max_steps=12)
    toy = generate(cfg)
    dataset = LeRobotDataset("local/recap_toy", root=toy)
    positive = np.arange(dataset.num_frames) % 3 == 0
    advantage = np.random.default_rng(0).normal(size=dataset.num_frames).astype(np.float32)
    add = {"advantage_positive": (positive, {"dtype": "bool", "shape": [1], "names": None}),
           "advantage": (advantage, {"dtype": "float32", "shape": [1], "names": None})}
    return write_modified_copy(dataset, root / "adv", "local/recap_adv", add=add)


def lerobot_train_tiny(policy_type: str, dataset: Path, tokenizer: Path, out: Path, *flags: str) -> str:
    """`lerobot-train` in a subprocess, through the tiny-π launcher (tests/tiny_models.py)."""
    def flag(value) -> str:
        return json.dumps(value, separators=(",", ":")) if isinstance(value, list) else str(value)

    policy_flags = [f"--policy.{k}={flag(v)}" for k, v in TINY_PI_FLAGS.items()]
    cmd = [
        sys.executable, str(TESTS / "tiny_models.py"), "lerobot-train",
        f"--policy.type={policy_type}", *policy_flags, f"--policy.tokenizer_name={tokenizer}",
        "--policy.push_to_hub=false", "--dataset.repo_id=local/recap_adv", f"--dataset.root={dataset}",
        *flags, f"--output_dir={out}", "--steps=3", "--batch_size=4", "--num_workers=0",
        "--log_freq=1", "--save_freq=3", "--seed=0",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", list(VARIANTS))
def test_lerobot_train_save_reload_act(tiny_pi, tokenizer, advantage_dataset, tmp_path, policy_type):
    from lerobot.policies.factory import make_pre_post_processors

    _, policy_cls, _ = VARIANTS[policy_type]
    torch.manual_seed(0)
    base = tmp_path / "base"
    policy_cls(tiny_config(policy_type, tokenizer)).save_pretrained(base)
    # AWR weighting runs the per-sample loss path (forward(batch, reduction="none")) of a π policy.
    log = lerobot_train_tiny(
        policy_type, advantage_dataset, tokenizer, tmp_path / "out",
        f"--policy.base_model={base}", "--policy.cfg_beta=1.5", "--sample_weighting.type=awr",
    )  # fmt: skip
    assert "step:3" in log and "loss:" in log and "sample_weight_mean_weight" in log
    assert f"weight tensors from {base}" in log  # the base model was loaded and verified
    saved = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    shutil.rmtree(base)  # the checkpoint holds every weight: from_pretrained must not need the base

    policy = policy_cls.from_pretrained(saved)
    assert policy.config.cfg_beta == 1.5 and policy.config.base_model == str(base)
    weights = load_file(saved / "model.safetensors")
    for key, value in weights.items():
        assert torch.equal(policy.state_dict()[key], value), key
    steps = json.loads((saved / "policy_preprocessor.json").read_text())["steps"]
    assert [s["registry_name"] for s in steps][1:3] == ["to_batch_processor", "recap_advantage_indicator"]

    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(saved))
    obs = {CAMERA: torch.rand(3, 32, 32), OBS_STATE: torch.tensor([0.4, 0.6]), "task": TASK}
    batch = pre(obs)
    assert batch["task"][0].count("Advantage: positive") == 1
    torch.manual_seed(0)
    guided = post(policy.predict_action_chunk(batch))
    policy.config.cfg_beta = 1.0
    torch.manual_seed(0)
    conditional = post(policy.predict_action_chunk(batch))
    assert guided.shape == conditional.shape == (1, 4, 2)
    assert torch.isfinite(guided).all() and not torch.allclose(guided, conditional)
    policy.reset()
    assert policy.select_action(batch).shape == (1, 2)
