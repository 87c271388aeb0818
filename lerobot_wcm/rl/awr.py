"""AWR for any LeRobot policy with a per-sample loss, as a `lerobot-train` sample-weighting type.

    lerobot-train --policy.type=pi05 --dataset.repo_id=user/data_advantages ... \
        --sample_weighting.type=awr [--sample_weighting.extra_params='{beta: 1.0, w_max: 20.0}']

Each sample's loss is weighted by w = min(exp(Â/β), w_max), with Â the `advantage` column (written
by `lerobot-wcm label-advantages`) standardised by the dataset's own mean and std. With
`extra_params='{column: return}'` it weights by the `return` column of `label-returns` instead:
reward-weighted regression, no critic at all, which is the control that says what a critic adds.

Why a sample-weighting type and not policy subclasses: lerobot-train already multiplies
`policy.forward(batch, reduction="none")` by the weights of a `SampleWeighter` and normalises by
their sum, so one weighter serves π0, π0.5, SmolVLA and every future policy with a per-sample loss,
without a new policy type, checkpoint format or processor. The only glue is registering the type
(LeRobot's factory knows only `rabc` and `uniform`): `lerobot_wcm.compat.register_awr_weighting`.
Policies whose `forward` has no `reduction` argument (ACT, Diffusion) get a clear error;
`lerobot_wcm.rl.weighted` adds the per-sample loss to ACT (`--policy.type=weighted_act`).
"""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import torch
from lerobot.utils.sample_weighting import SampleWeighter, SampleWeightingConfig

from lerobot_wcm.constants import ADVANTAGE_KEY, RETURN_KEY

AWR_DEFAULTS = {"beta": 1.0, "w_max": 20.0}
# The columns a weight may be computed from (the critic's advantage, or the return alone: RWR), and
# the command that writes each.
WEIGHT_COLUMNS = {ADVANTAGE_KEY: "label-advantages --critic=...", RETURN_KEY: "label-returns"}


def awr_weights(advantage: torch.Tensor, beta: float, w_max: float) -> torch.Tensor:
    """w = min(exp(Â/β), w_max) of standardised advantages Â (computed in log space, no overflow)."""
    return torch.exp(torch.clamp(advantage / beta, max=math.log(w_max)))


class AWRWeighter(SampleWeighter):
    """Per-sample AWR weights from the batch's `advantage` column (or `return`: RWR)."""

    def __init__(self, mean: float, std: float, beta: float, w_max: float, device: torch.device | str = "cpu",
                 column: str = ADVANTAGE_KEY):  # fmt: skip
        if beta <= 0 or w_max < 1:
            raise ValueError(f"AWR needs beta > 0 and w_max >= 1, got beta={beta}, w_max={w_max}.")
        if not std > 0:
            raise ValueError(f"The {column} column has std {std}: every value is the same, so AWR cannot weight.")
        self.mean, self.std, self.beta, self.w_max, self.device = mean, std, beta, w_max, torch.device(device)
        self.column = column
        self._n, self._sum, self._clipped = 0, 0.0, 0

    def compute_batch_weights(self, batch: dict) -> tuple[torch.Tensor, dict]:
        if self.column not in batch:
            raise KeyError(
                f"AWR needs the {self.column!r} column in the training batch; train on a dataset written by "
                f"`lerobot-wcm {WEIGHT_COLUMNS[self.column]}`."
            )
        adv = torch.as_tensor(batch[self.column], dtype=torch.float32, device=self.device).reshape(-1)
        w = awr_weights((adv - self.mean) / self.std, self.beta, self.w_max)
        clipped = int((w >= self.w_max * (1 - 1e-6)).sum())
        self._n, self._sum, self._clipped = self._n + len(w), self._sum + float(w.sum()), self._clipped + clipped
        return w, {"mean_weight": float(w.mean()), "max_weight": float(w.max()), "clipped_fraction": clipped / len(w)}

    def get_stats(self) -> dict:
        n = max(self._n, 1)
        return {"type": "awr", "mean_weight": self._sum / n, "clipped_fraction": self._clipped / n}


def check_per_sample_loss(policy: torch.nn.Module) -> None:
    """Sample weighting calls forward(batch, reduction="none"): refuse policies without it, by name."""
    if "reduction" not in inspect.signature(policy.forward).parameters:
        name = getattr(policy, "name", type(policy).__name__)
        hint = " Use --policy.type=weighted_act, ACT with a per-sample loss." if name == "act" else ""
        raise ValueError(
            f"Policy '{name}' has no per-sample loss (forward(batch, reduction='none')), so it cannot be "
            f"trained with --sample_weighting.{hint} Policies that have one: pi0, pi05, smolvla, weighted_act."
        )


def make_awr_weighter(
    config: SampleWeightingConfig, policy: torch.nn.Module, device: torch.device, dataset_root: str | None,
    dataset_repo_id: str | None,
) -> AWRWeighter:
    """The `awr` sample weighter: Â standardised by the training dataset's statistics of its column."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    check_per_sample_loss(policy)
    known = [*AWR_DEFAULTS, "column"]
    unknown = set(config.extra_params) - set(known)
    if unknown:
        raise ValueError(f"Unknown AWR parameters {sorted(unknown)} in --sample_weighting.extra_params; known: {known}.")
    params = {**AWR_DEFAULTS, "column": ADVANTAGE_KEY, **config.extra_params}
    column = params["column"]
    if column not in WEIGHT_COLUMNS:
        raise ValueError(f"AWR weighs by one of {list(WEIGHT_COLUMNS)}, not {column!r} (--sample_weighting.extra_params).")
    meta = LeRobotDatasetMetadata(dataset_repo_id, root=Path(dataset_root) if dataset_root else None)
    if column not in meta.features:
        raise ValueError(
            f"Dataset {dataset_repo_id} has no {column!r} column: label it first with "
            f"`lerobot-wcm {WEIGHT_COLUMNS[column]} --dataset.repo_id=...`."
        )
    stats = meta.stats[column]
    mean, std = (float(torch.as_tensor(stats[k]).reshape(-1)[0]) for k in ("mean", "std"))
    return AWRWeighter(mean, std, float(params["beta"]), float(params["w_max"]), device, column)
