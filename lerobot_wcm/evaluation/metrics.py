"""Pure metric functions for evaluating a critic on whole episodes (numpy only).

All values live in the normalised return space ([-1, 1]), so no normalisation constants are needed.
Success-vs-failure AUROCs compare episodes at the same *absolute* step (DESIGN.md §5): successful
episodes are shorter, so comparing at fractions of each episode's own length is confounded.
A categorical critic's episodes also carry the per-frame entropy and quantiles of its value
distribution, and `critic_metrics` then adds `uncertainty` (`uncertainty_metrics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# Quantiles of the median successful length at which the matched-step AUROC is reported.
AUROC_QUANTILES = {"auroc_25": 0.25, "auroc_50": 0.5, "auroc_75": 0.75}
# Levels of a categorical critic's value quantiles that evaluation keeps per frame: the 10-90%
# band and the median (EpisodeValues.quantiles' columns, in this order).
VALUE_QUANTILES = (0.1, 0.5, 0.9)


@dataclass
class EpisodeValues:
    """Predicted values and target returns of one episode."""

    episode_index: int
    values: np.ndarray  # predicted V_t, shape [T], normalised return space ([-1, 1])
    returns: np.ndarray  # target G_t, shape [T], same space
    success: bool
    kind: str | None = None  # one of EPISODE_KINDS, or None when unknown
    # Categorical critics only (None for mse): entropy [T] of the value distribution in nats, and
    # its quantiles [T, len(VALUE_QUANTILES)] at VALUE_QUANTILES.
    entropy: np.ndarray | None = None
    quantiles: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.values = np.asarray(self.values, dtype=np.float64).reshape(-1)
        self.returns = np.asarray(self.returns, dtype=np.float64).reshape(-1)
        if self.values.shape != self.returns.shape:
            raise ValueError(
                f"episode {self.episode_index}: values {self.values.shape} != returns {self.returns.shape}"
            )
        if len(self.values) == 0:
            raise ValueError(f"episode {self.episode_index} is empty")
        if self.entropy is not None:
            self.entropy = np.asarray(self.entropy, dtype=np.float64).reshape(-1)
            if self.entropy.shape != self.values.shape:
                raise ValueError(f"episode {self.episode_index}: entropy {self.entropy.shape} != values {self.values.shape}")
        if self.quantiles is not None:
            self.quantiles = np.asarray(self.quantiles, dtype=np.float64)
            if self.quantiles.shape != (len(self.values), len(VALUE_QUANTILES)):
                raise ValueError(
                    f"episode {self.episode_index}: quantiles {self.quantiles.shape}, expected "
                    f"{(len(self.values), len(VALUE_QUANTILES))} (one column per level of {VALUE_QUANTILES})"
                )

    def __len__(self) -> int:
        return len(self.values)


def rankdata(x: np.ndarray) -> np.ndarray:
    """1-based ranks with ties given their average rank (like scipy.stats.rankdata)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    # Boundaries of runs of equal values in the sorted array.
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], len(x)]
    avg = (starts + ends + 1) / 2.0  # mean of ranks starts+1 .. ends
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation; NaN when either input is constant or has fewer than 2 points."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if len(x) < 2:
        return math.nan
    dx, dy = x - x.mean(), y - y.mean()
    denom = math.sqrt(float(dx @ dx) * float(dy @ dy))
    if denom == 0.0:
        return math.nan
    return float(np.clip((dx @ dy) / denom, -1.0, 1.0))


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (Pearson on average ranks); NaN for constant inputs."""
    return pearson(rankdata(x), rankdata(y))


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Probability that a positive scores above a negative (ties count 1/2): Mann-Whitney U.

    NaN when one class is missing.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    n_pos = int(labels.sum())
    n_neg = len(labels) - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = rankdata(scores)
    u = ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def matched_step_auroc(episodes: list[EpisodeValues], step: int) -> float:
    """Success-vs-failure AUROC of V_step over the episodes still running at `step` (length > step)."""
    running = [ep for ep in episodes if len(ep) > step]
    scores = [ep.values[step] for ep in running]
    labels = [ep.success for ep in running]
    return auroc(np.array(scores), np.array(labels, dtype=bool))


def _median_success_length(episodes: list[EpisodeValues]) -> float:
    lengths = [len(ep) for ep in episodes if ep.success]
    return float(np.median(lengths)) if lengths else math.nan


def _matched_auroc_at_quantile(episodes: list[EpisodeValues], q: float) -> float:
    median_len = _median_success_length(episodes)
    if math.isnan(median_len):
        return math.nan
    return matched_step_auroc(episodes, round(q * median_len))


def _nanmean(xs: list[float]) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return float(np.mean(xs)) if xs else math.nan


def critic_metrics(episodes: list[EpisodeValues], gamma: float = 1.0) -> dict[str, Any]:
    """All critic-quality metrics for a set of episodes (see module docstring and DESIGN.md §5)."""
    if not episodes:
        raise ValueError("critic_metrics needs at least one episode")
    v_all = np.concatenate([ep.values for ep in episodes])
    g_all = np.concatenate([ep.returns for ep in episodes])
    err = v_all - g_all

    out: dict[str, Any] = {
        "mse": float(np.mean(err**2)),
        "mae": float(np.mean(np.abs(err))),
        "pearson": pearson(v_all, g_all),
        "spearman": spearman(v_all, g_all),
        # Within-episode correlations; constant episodes give NaN and are skipped.
        "per_episode": {
            "pearson": _nanmean([pearson(ep.values, ep.returns) for ep in episodes]),
            "spearman": _nanmean([spearman(ep.values, ep.returns) for ep in episodes]),
        },
    }

    for key, q in AUROC_QUANTILES.items():
        out[key] = _matched_auroc_at_quantile(episodes, q)
    out["auroc_last"] = auroc(
        np.array([ep.values[-1] for ep in episodes]), np.array([ep.success for ep in episodes], dtype=bool)
    )

    # One matched-step AUROC per failure kind: all successes vs the failures of that kind.
    successes = [ep for ep in episodes if ep.success]
    failures = [ep for ep in episodes if not ep.success]
    failure_kinds = sorted({ep.kind for ep in failures if ep.kind not in (None, "success")})
    out["auroc_by_kind"] = {
        kind: _matched_auroc_at_quantile(successes + [ep for ep in failures if ep.kind == kind], 0.5)
        for kind in failure_kinds
    }

    # A good critic's value should rise along a successful episode. The small tolerance keeps
    # float noise on flat stretches from counting as a decrease.
    mono_eps = [ep for ep in successes if len(ep) >= 2]
    out["monotonicity"] = {
        "frac_nondecreasing": _nanmean([float(np.mean(np.diff(ep.values) >= -1e-9)) for ep in mono_eps]),
        "spearman_time": _nanmean([spearman(ep.values, np.arange(len(ep))) for ep in mono_eps]),
    }

    # TD error with the reward implied by the returns, r_t = G_t - gamma * G_{t+1}:
    # V_t - (r_t + gamma V_{t+1}) = (V_t - G_t) - gamma (V_{t+1} - G_{t+1}).
    td = [
        np.abs((ep.values[:-1] - ep.returns[:-1]) - gamma * (ep.values[1:] - ep.returns[1:]))
        for ep in episodes
        if len(ep) >= 2
    ]
    out["td_error"] = float(np.mean(np.concatenate(td))) if td else math.nan
    # Only a categorical critic has a distribution: an mse critic's summary gets no new key.
    if any(ep.entropy is not None or ep.quantiles is not None for ep in episodes):
        out["uncertainty"] = uncertainty_metrics(episodes)
    return out


def episode_group(ep: EpisodeValues) -> str:
    """The episode's kind, or success/failure when its kind is unknown."""
    if ep.kind is not None:
        return ep.kind
    return "success" if ep.success else "failure"


def uncertainty_metrics(episodes: list[EpisodeValues]) -> dict[str, Any]:
    """Does a categorical critic know when it is wrong? Needs every episode's entropy and quantiles.

    Per frame t: H_t the entropy (nats, in [0, log(value_bins)]), e_t = |V_t - G_t| the error,
    [q10_t, q90_t] the central 80% interval of the value distribution.

    - mean_entropy, mean_entropy_by_kind: mean H_t over all frames / the frames of each kind
      (`episode_group`).
    - spearman_entropy_abs_error: Spearman of H_t and e_t over all frames; > 0 when the critic is
      less sure where it is more wrong.
    - auroc_entropy_worst_quarter: AUROC of H_t as a detector of the frames whose e_t is in the top
      quarter (above the 75th percentile of e); 0.5 is chance, NaN when no frame is above it.
    - episode_spearman_entropy_abs_error: the same Spearman over episodes, of their mean H and mean e.
    - coverage_10_90: the fraction of frames with q10_t <= G_t <= q90_t (0.8 for a calibrated
      distribution; lower is over-confident), and mean_width_10_90, the mean of q90_t - q10_t.
    """
    missing = [ep.episode_index for ep in episodes if ep.entropy is None or ep.quantiles is None]
    if missing:
        raise ValueError(f"episodes {missing[:10]} have no entropy or quantiles; evaluate them with the same critic")
    h = np.concatenate([ep.entropy for ep in episodes])
    err = np.abs(np.concatenate([ep.values - ep.returns for ep in episodes]))
    g = np.concatenate([ep.returns for ep in episodes])
    q = np.concatenate([ep.quantiles for ep in episodes])
    lo, hi = q[:, VALUE_QUANTILES.index(0.1)], q[:, VALUE_QUANTILES.index(0.9)]
    groups: dict[str, list[np.ndarray]] = {}
    for ep in episodes:
        groups.setdefault(episode_group(ep), []).append(ep.entropy)
    return {
        "mean_entropy": float(h.mean()),
        "mean_entropy_by_kind": {k: float(np.concatenate(v).mean()) for k, v in sorted(groups.items())},
        "spearman_entropy_abs_error": spearman(h, err),
        "auroc_entropy_worst_quarter": auroc(h, err > np.quantile(err, 0.75)),
        "episode_spearman_entropy_abs_error": spearman(
            np.array([ep.entropy.mean() for ep in episodes]),
            np.array([np.abs(ep.values - ep.returns).mean() for ep in episodes]),
        ),
        "coverage_10_90": float(np.mean((lo <= g) & (g <= hi))),
        "mean_width_10_90": float(np.mean(hi - lo)),
    }


def to_jsonable(obj: Any) -> Any:
    """Recursively convert numpy types to Python ones, and NaN/inf to None, so json.dumps is strict-safe."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def stall_pair_win_rates(
    episodes: list[EpisodeValues], reset_ids: dict[int, int], tie_tol: float = 1e-6
) -> dict[int, float]:
    """How well a critic tells each stall from the success it was paired with, per reset id.

    A stall starts from the same reset state as a success (same reset id) and follows it until it
    freezes. For every reset id that holds one successful `success` episode and one `stall`
    episode, this is the matched-step win rate of the success: over the steps t both episodes
    reach, the fraction with V_success[t] > V_stall[t], ties (within `tie_tol`) counting 1/2.
    Before the freeze both see the same frames, so those steps are ties for any critic; 0.5 means
    no discrimination, 1 means the success is ranked above its stall at every step.
    `reset_ids` maps episode index -> reset id.
    """
    pairs: dict[int, dict[str, EpisodeValues]] = {}
    for ep in episodes:
        if ep.kind == "stall" or (ep.kind == "success" and ep.success):
            pairs.setdefault(int(reset_ids[ep.episode_index]), {})[ep.kind] = ep
    out = {}
    for reset_id, pair in sorted(pairs.items()):
        if len(pair) < 2:
            continue
        n = min(len(pair["success"]), len(pair["stall"]))
        diff = pair["success"].values[:n] - pair["stall"].values[:n]
        out[reset_id] = float(np.mean(np.where(np.abs(diff) <= tie_tol, 0.5, diff > 0)))
    return out


def bootstrap_mean_ci(
    x: np.ndarray, n_boot: int = 10_000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """Mean of `x` and its percentile bootstrap CI (resampling the entries of `x`); NaNs when len(x) < 2."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if len(x) < 2:
        return (float(x.mean()) if len(x) else math.nan), math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n_boot, len(x)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(x.mean()), float(lo), float(hi)


def stall_gap(
    episodes_a: list[EpisodeValues],
    episodes_b: list[EpisodeValues],
    reset_ids: dict[int, int],
    n_boot: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Paired stall discrimination of critic a minus critic b on the same episodes, with a bootstrap CI.

    Per held-out stall/success pair (one reset id each), the gap is a's `stall_pair_win_rates`
    minus b's; the result is the mean gap over pairs and a percentile bootstrap CI that resamples
    the pairs (the reset groups), so it accounts for which reset states happen to be held out,
    not for training noise (one training seed). NaN CI with fewer than 2 pairs.
    """
    a, b = stall_pair_win_rates(episodes_a, reset_ids), stall_pair_win_rates(episodes_b, reset_ids)
    common = sorted(a.keys() & b.keys())
    gaps = np.array([a[r] - b[r] for r in common])
    gap, lo, hi = bootstrap_mean_ci(gaps, n_boot=n_boot, level=level, seed=seed)
    return {
        "gap": gap,
        "ci_low": lo,
        "ci_high": hi,
        "level": level,
        "n_pairs": len(common),
        "win_rate_a": _nanmean([a[r] for r in common]),
        "win_rate_b": _nanmean([b[r] for r in common]),
        "per_pair": {r: {"a": a[r], "b": b[r]} for r in common},
    }
