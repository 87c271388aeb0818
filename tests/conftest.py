"""Shared fixtures: a tiny generated dataset, its labelled copy, and tiny local HF models."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

# Nothing in the suite may reach the Hub: every model and dataset is built locally.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

# The plugin's entry point, as lerobot-train and lerobot-eval reach it through discovery: it
# registers the plugin's types and applies the LeRobot 0.6.1 workarounds (lerobot_wcm.compat).
import lerobot_policy_wcm  # noqa: E402, F401

TRAIN_STEPS = 200


def dir_digest(root: Path) -> dict[str, str]:
    """Content hash of every file under root: proves a tool left its input untouched."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(root).rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory) -> Path:
    from lerobot_wcm.data.datagen.toy import ToyGenConfig, generate

    root = tmp_path_factory.mktemp("data") / "toy"
    return generate(ToyGenConfig(output_dir=root, repo_id="local/toy", episodes_per_kind=3, seed=0))


@pytest.fixture(scope="session")
def labelled_dataset(toy_dataset, tmp_path_factory) -> Path:
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    out = tmp_path_factory.mktemp("labelled") / "toy_returns"
    cfg = LabelReturnsConfig(
        dataset=DatasetSource(repo_id="local/toy", root=str(toy_dataset)), output_dir=out, output_repo_id="local/toy_returns"
    )
    return label_returns(cfg)


@pytest.fixture(scope="session")
def labelled_meta(labelled_dataset):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/toy_returns", root=labelled_dataset)


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory) -> Path:
    from tiny_models import save_tiny_clip_text

    return save_tiny_clip_text(tmp_path_factory.mktemp("models") / "tiny_clip")


@pytest.fixture(scope="session")
def tiny_vit(tmp_path_factory) -> Path:
    from tiny_models import save_tiny_vit

    return save_tiny_vit(tmp_path_factory.mktemp("models") / "tiny_vit")


@pytest.fixture(scope="session")
def tiny_gemma(tmp_path_factory) -> Path:
    """A 2-layer Gemma-3 text decoder 48 wide: not the test critics' dim_model (32), so the hf_lm
    trunk's projections change the width."""
    from tiny_models import save_tiny_gemma3_text

    return save_tiny_gemma3_text(tmp_path_factory.mktemp("models") / "tiny_gemma", hidden_size=48)


@pytest.fixture(params=["transformer", "frame_stack", "hf_lm"])
def trunk_flags(request) -> dict:
    """make_critic flags for each trunk (hf_lm on the tiny Gemma-3), for tests that hold for all."""
    if request.param == "hf_lm":
        return {"trunk": "hf_lm", "trunk_pretrained_name": str(request.getfixturevalue("tiny_gemma"))}
    return {"trunk": request.param}


@pytest.fixture(scope="module")
def tiny_pi():
    """π0 / π0.5 built while a test module runs are tiny (tests/tiny_models.py)."""
    from tiny_models import patch_tiny_pi

    patchers = patch_tiny_pi()
    yield
    for p in patchers:
        p.stop()


@pytest.fixture(scope="session")
def tokenizer(tmp_path_factory) -> Path:
    """A local byte-level BPE tokenizer for the tiny π policies."""
    from tiny_models import save_tiny_bpe_tokenizer

    return save_tiny_bpe_tokenizer(tmp_path_factory.mktemp("pi_tokenizer") / "tokenizer")


def run_lerobot_train(out: Path, steps: int, *flags: str) -> str:
    """Run a real `lerobot-train` on CPU with the given flags; return its log (stderr)."""
    cmd = [
        str(Path(sys.executable).parent / "lerobot-train"),
        *flags,
        f"--output_dir={out}",
        f"--steps={steps}",
        "--num_workers=0",
        f"--log_freq={max(steps // 3, 1)}",
        f"--save_freq={steps}",
        "--seed=0",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stderr


def lerobot_train(repo_id: str, root: Path, out: Path, steps: int, *flags: str) -> str:
    """Train a WCM critic with `lerobot-train --reward_model.type=wcm`; return its log."""
    return run_lerobot_train(
        out, steps, "--reward_model.type=wcm", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
        "--reward_model.text_encoder=null", "--reward_model.device=cpu", *flags,
    )


@pytest.fixture(scope="session")
def trained(labelled_dataset, tmp_path_factory) -> Path:
    """A critic trained by a real `lerobot-train` run on the labelled toy dataset."""
    out = tmp_path_factory.mktemp("train") / "wcm"
    log = lerobot_train(
        "local/toy_returns",
        labelled_dataset,
        out,
        TRAIN_STEPS,
        "--reward_model.dim_model=64",
        "--reward_model.cnn_channels=[16,32,64]",
        "--reward_model.sigreg_num_directions=256",
        "--reward_model.optimizer_lr=1e-3",
        "--batch_size=16",
    )
    (out / "train.log").write_text(log)
    return out


@pytest.fixture(scope="session")
def advantages(trained, labelled_dataset, tmp_path_factory) -> Path:
    """The labelled toy dataset with the trained critic's values and 5-step advantages."""
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    before = dir_digest(labelled_dataset)
    out = tmp_path_factory.mktemp("adv") / "toy_adv"
    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("local/toy_returns", str(labelled_dataset)), output_dir=out, n_step=5)
    path = label_advantages(cfg)
    assert dir_digest(labelled_dataset) == before
    return path
