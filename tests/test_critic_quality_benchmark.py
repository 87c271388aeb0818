"""benchmarks/critic_quality.py: sweep aliases are honest, and its plot groups the sweeps."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "critic_quality.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("critic_quality", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _flags(flags: list[str]) -> dict[str, str | float]:
    parsed = {}
    for flag in flags:
        key, value = flag.split("=", 1)
        try:
            parsed[key] = float(value)
        except ValueError:
            parsed[key] = value
    return parsed


def test_sweep_aliases_train_the_critic_they_report(bench):
    # An alias is trained once under its target's name, so the flags must mean the same model.
    for alias, target in bench.SAME_AS.items():
        assert _flags(bench.CRITICS[alias]) == _flags(bench.CRITICS[target]), alias


def test_panels_group_and_sort_the_sweeps(bench):
    names = ["single_frame", "wcm_k5", "wcm_k1", "wcm_lambda0.5", "wcm_lambda0", "wcm"]
    assert bench.panels(names) == {
        "critic": [(0, "single_frame"), (5, "wcm")],
        "K (λ = 0.4)": [(1, "wcm_k1"), (5, "wcm_k5")],
        "λ (K = 3)": [(0.0, "wcm_lambda0"), (0.5, "wcm_lambda0.5")],
    }
    assert list(bench.panels(["wcm"])) == ["critic"]


def test_plot_results_writes_a_png_with_missing_stall_scores(bench, tmp_path):
    stat = {"mean": 0.8, "std": 0.02}
    none = {"mean": None, "std": None}  # a split without stall episodes
    results = {
        name: {"auroc_50": stat, "auroc_stall": none if name == "wcm_k2" else stat, "spearman": stat, "seeds": 3}
        for name in ["single_frame", "wcm", "wcm_k1", "wcm_k2", "wcm_lambda0.1"]
    }
    path = bench.plot_results(results, tmp_path / "sub" / "quality.png", "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
