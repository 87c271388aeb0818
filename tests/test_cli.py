"""The `lerobot-wcm` console script: subcommands listed, and a start-up free of heavy imports."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


def test_help_lists_commands_without_importing_torch():
    code = "import sys; from lerobot_wcm.cli import main; main(['--help']); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "label-returns" in out and "make-dataset" in out and "demo" in out
    assert out.strip().splitlines()[-1] == "False"


def test_console_script_unknown_command_fails():
    exe = Path(sys.executable).parent / "lerobot-wcm"
    proc = subprocess.run([str(exe), "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown command" in proc.stderr


def test_make_dataset_toy_is_deterministic(tmp_path):
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.constants import EPISODE_KIND_KEY, EPISODE_KINDS, RESET_ID_KEY
    from lerobot_wcm.data.datagen.cli import main

    for name in ("a", "b"):
        main(["toy", f"--output_dir={tmp_path / name}", "--episodes_per_kind=1", "--seed=3"])
    a, b = (LeRobotDataset("x", root=tmp_path / n).hf_dataset.with_format("numpy") for n in ("a", "b"))
    assert np.array_equal(np.asarray(a["observation.state"]), np.asarray(b["observation.state"]))
    assert np.array_equal(np.asarray(a["observation.images.top"]), np.asarray(b["observation.images.top"]))
    kinds = {EPISODE_KINDS[int(k)] for k in a[EPISODE_KIND_KEY]}
    assert kinds == set(EPISODE_KINDS)
    ep, kind, reset = (np.asarray(a[c]).reshape(-1) for c in ("episode_index", EPISODE_KIND_KEY, RESET_ID_KEY))
    first = {int(e): (int(kind[ep == e][0]), int(reset[ep == e][0])) for e in np.unique(ep)}
    stall = [r for k, r in first.values() if EPISODE_KINDS[k] == "stall"]
    success = [r for k, r in first.values() if EPISODE_KINDS[k] == "success"]
    assert stall and sorted(stall) == sorted(success)  # every stall shares its success's reset


@pytest.mark.parametrize("flag", ["--episodes_per_kind=0", "--max_steps=0", "--image_size=1", "--fps=0"])
def test_make_dataset_toy_refuses_sizes_that_give_no_data(tmp_path, flag):
    from lerobot_wcm.cli import main

    with pytest.raises(ValueError, match="toy generator needs"):
        main(["make-dataset", "toy", f"--output_dir={tmp_path / 'out'}", flag])
    assert not (tmp_path / "out").exists()
