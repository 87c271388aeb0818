"""Off-policy RL on MetaWorld: can a critic pick the better actions out of a mixed-quality buffer?

    python benchmarks/offpolicy.py [--quick] [--tasks button-press-v3 handle-press-v3 door-open-v3] \
        [--seeds 0 1 2] [--arms ...] [--rounds 2] [--jobs 2] \
        [--json benchmarks/results/offpolicy.json] [--plot benchmarks/results/offpolicy.png]

The env is ``--env.type=metaworld_wcm --env.obs_type=state`` (hand, objects and goal of the current
frame, 20 fps, no rendering): CPU-sized, so that 3 tasks x 3 seeds x 7 arms x 2 rounds fit in hours.
For each task and seed (each gets its own buffer, critics and policies; ACT reads no instruction):

1. **Buffer (round 0).** ``make-dataset metaworld --obs_type=state --demo_noise=...``: per group, a
   scripted success, a stall and ``--demo_noise`` noisy demonstrations from its reset state, a
   near-success and a random episode. An SFT policy (ACT trained on the buffer's successes) then runs
   ``--sft_rollouts`` episodes with ``collect-rollouts``, merged into the buffer (kind ``rollout``).
   This is the paper's buffer: SFT data, rollouts and typical failures.
2. **Round 1.** ``label-returns``; three critics with ``lerobot-train --reward_model.type=wcm``
   (``CRITICS``: single-frame, history with λ=0, WCM); ``label-advantages`` with the frozen
   estimator; then one policy per arm (``ARMS``), all ACT of the same size, seed and steps
   (``--policy_steps``, the preset's 1,000 by default; ``benchmarks/offpolicy_steps.py`` measures
   success against steps on one cell, to choose it):
   ``bc`` (every episode), ``filtered_bc`` (the success episodes), ``awr_<critic>``
   (``weighted_act``, ``--sample_weighting.type=awr``) and ``recap_<critic>`` (``recap_act``, the
   advantage indicator, dropout 0.3, conditioned on positive at inference), and
   ``filtered_awr_<critic>``: AWR's critic and advantages, the policy trained on the success
   episodes only (does a critic add anything to the success labels?).
3. **Round 2.** Each arm's round-1 policy collects ``--round_rollouts`` episodes, merged into the
   buffer; that arm's critic (if any) is trained again on it, the advantages relabelled and the
   policy trained again (from scratch, same steps; with ``--init sft`` round 1 fine-tunes the SFT
   policy and round r the arm's round r - 1 policy instead, as the paper's algorithms do).
4. **Evaluation** of every policy with LeRobot's own ``lerobot-eval`` (deterministic: ACT's mean
   chunk), ``--eval_episodes`` episodes from reset seeds that neither the buffer nor any rollout used.
   The SFT policy is evaluated so too, as round 0 (``SFT_ARM``): the policy the loop starts from, so
   that ``gain_over_sft`` says whether post-training improved it.

**The estimator is chosen on a development task only** (``--dev_task``, seed 0, never reported),
with the WCM critic and AWR, in two stages: N-step with N in {1, 5, 10}, Monte Carlo and GAE(λ=0.95),
each with per-task or per-episode normalisation (``ESTIMATORS`` x ``NORMALIZATIONS``), at AWR's
β = 1; then the AWR temperature β in ``BETAS`` with the best of those (a tie goes to the earlier
entry: the simpler estimator, the larger β). The choice is frozen for every critic, arm and
reported task. The development run also labels the buffer with every critic
at N=10 (the estimator of the previous benchmark, where AWR with WCM scored 0 of 60) and plots the
AWR weight along the successes by phase (the last two panels of ``--plot``).

**Tasks** were chosen by ``--screen`` before any critic or arm ran: candidates in a fixed order (push,
pick-place, sweep-into, coffee-push, basketball, hammer, assembly, soccer), kept while seed 0's SFT
policy succeeds in [0.1, 0.9] of its 30 rollouts (room to improve, and to fail); the first kept is
the development task, the next three are reported. On drawer-open and button-press (the previous
benchmark's and the on-policy one's tasks) this SFT policy already succeeds in every rollout.

Every step is resumable (finished steps are kept under ``--out_dir``; a cell-round's result file marks
the arms it holds done) and ``--json`` is rewritten as each cell-round finishes, with every seed's per-episode successes.
The ``--json`` of an earlier run with the same settings is also a resume point when its ``--out_dir``
is gone (another machine, a fresh checkout): its recorded cells and development selection are not
run again. A cell with only some rounds (or some arms of a round) recorded, and the policies those
build on gone, runs again whole, and its new
results replace the recorded ones, unless only the round-0 buffer is gone: it is rebuilt, and when the
recorded critic-free arms retrained on it repeat their evaluations episode for episode, the recorded
results stay and only the added arms run (``buffer_reproduces``: bc and filtered BC, one of them
with both outcomes). Training is bit-reproducible on one machine but not across
machines (measured: the same commands gave other policies in another session), so a round 2 built on
retrained round-1 policies would not follow from the recorded round 1. Cells run whole, all rounds in
one job, so a stopped run loses only its unfinished cell-rounds. The
report gives per task and arm the mean and sample std (ddof=1) over seeds and a 95% Wilson interval
over all evaluation episodes, and for each adjacent pair of the order the issue hopes for
(``GOAL_PAIRS``) the success difference with a 95% paired hierarchical bootstrap interval
(``ranking``: every arm of a cell is evaluated from the same resets), and for each arm the same
interval on its round-to-round difference (``loop_gain``: does one more turn of the loop help?)
and on its difference from the SFT policy (``gain_over_sft``: is the post-trained policy better?).
``--jobs 2`` runs two cells side by side (one per core), ``--arm_jobs 2`` a cell's arms, and
``--cells TASK:SEED ...`` only those cells (a cell whole in one session, on both cores). ``--markdown --json PATH`` prints the
README's tables from a results JSON. With ``--choice`` nothing is chosen, so the development task
may be a task of the grid: that is how a new arm is first tried there (``--tasks push-v3 --seeds 0
--choice mc/per_task/1.0 --rounds 1 --arms ...``, in an ``--out_dir`` of its own).
"""

from __future__ import annotations

import argparse
import json
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from lerobot_wcm.constants import ADVANTAGE_KEY, RETURN_KEY
from lerobot_wcm.experiment import ABLATIONS, bin_path, episodes_flag, run, success_summary, write_json_atomic

CRITICS = {"single_frame": ABLATIONS["single_frame"], "lambda0": ABLATIONS["history_lambda0"], "wcm": ABLATIONS["wcm"]}
CRITIC_FLAGS = ["--reward_model.chunk_size=8", "--reward_model.dim_model=64", "--reward_model.n_heads=4",
                "--reward_model.dim_feedforward=256", "--reward_model.value_hidden_dim=128"]  # fmt: skip
# The budget rule cuts RECAP to WCM and single-frame first (recap_lambda0 is not run).
# Filtered AWR (AWR's weights on the success episodes only) asks whether a critic adds anything to
# the success labels; it joined the grid after it beat AWR and matched filtered BC on the dev task.
ALL_ARMS = ("bc", "filtered_bc", "awr_single_frame", "awr_lambda0", "awr_wcm", "recap_single_frame", "recap_lambda0",
            "recap_wcm", "filtered_awr_single_frame", "filtered_awr_lambda0", "filtered_awr_wcm", "filtered_rwr",
            "sft_data")  # fmt: skip
# filtered_rwr (the successes weighted by their return alone, no critic) is the control that says
# what filtered AWR's critics add: on the dev task it fell below filtered BC, so it is in the grid.
# sft_data trains on the SFT policy's own data (the generated successes): afresh it is the SFT policy
# again; with --init sft it is the SFT policy trained on for as many steps as every fine-tuned arm,
# the control that says whether an arm's gain over the SFT policy is more than longer training.
DEFAULT_ARMS = [a for a in ALL_ARMS if a not in ("recap_lambda0", "sft_data")]
# Round 0's one arm: the SFT policy that collected the buffer's rollouts, where the loop starts.
SFT_ARM = "sft"
ESTIMATORS = {"n1": ["--n_step=1"], "n5": ["--n_step=5"], "n10": ["--n_step=10"], "mc": ["--n_step=inf"],
              "gae": ["--gae_lambda=0.95"]}  # fmt: skip
NORMALIZATIONS = ("per_task", "per_episode")
# A state-only ACT (the on-policy benchmark's SFT network): chunks of 10 actions, 5 executed.
ACT_FLAGS = [
    "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.use_vae=false",
    "--policy.pretrained_backbone_weights=null", "--policy.dim_model=64", "--policy.n_heads=4",
    "--policy.dim_feedforward=256", "--policy.n_encoder_layers=2", "--policy.n_decoder_layers=1",
    "--policy.chunk_size=10", "--policy.n_action_steps=5", "--policy.optimizer_lr=3e-4",
    "--policy.optimizer_lr_backbone=3e-4", "--policy.dropout=0.0",
]
BETAS = (1.0, 0.3, 0.1)  # AWR's temperature on standardised advantages (w = min(exp(Â/β), 20))


def awr_flags(beta: float, column: str | None = None) -> list[str]:
    """AWR's lerobot-train flags; `column="return"` weighs by the return alone (RWR: no critic)."""
    extra = f", column: {column}" if column else ""
    return ["--sample_weighting.type=awr", f"--sample_weighting.extra_params={{beta: {beta}, w_max: 20.0{extra}}}"]

# collect-rollouts --seed of each rollout set, and lerobot-eval's reset seeds: disjoint streams.
SFT_ROLLOUT_SEED, ROUND_ROLLOUT_SEED, EVAL_SEED = 100, 200, 30_000_000
# The order the issue hopes for, one adjacent pair at a time (better, worse): each is tested on its own.
GOAL_PAIRS = (("awr_wcm", "awr_lambda0"), ("awr_lambda0", "awr_single_frame"), ("awr_single_frame", "filtered_bc"),
              ("filtered_bc", "bc"), ("recap_wcm", "recap_single_frame"), ("recap_single_frame", "filtered_bc"))  # fmt: skip
# The same order within the successes: does a critic's weighting beat imitating every success alike?
FILTERED_AWR_PAIRS = (("filtered_awr_wcm", "filtered_awr_lambda0"), ("filtered_awr_lambda0", "filtered_awr_single_frame"),
                      ("filtered_awr_single_frame", "filtered_bc"), ("filtered_awr_wcm", "filtered_bc"),
                      ("filtered_awr_wcm", "awr_wcm"), ("filtered_awr_wcm", "filtered_rwr"),
                      ("filtered_rwr", "filtered_bc"))  # fmt: skip
PRESETS = {
    False: {"episodes_per_kind": 10, "demo_noise": [0.5, 1.0, 2.0], "sft_rollouts": 30, "round_rollouts": 30,
            "critic_steps": 500, "policy_steps": 1000, "eval_episodes": 50, "seeds": [0, 1, 2]},
    True: {"episodes_per_kind": 1, "demo_noise": [1.0], "sft_rollouts": 2, "round_rollouts": 2,
           "critic_steps": 4, "policy_steps": 4, "eval_episodes": 2, "seeds": [0]},
}  # fmt: skip
EPISODE_LENGTH = 60
_print_lock = threading.Lock()
# The arms that check a rebuilt buffer (`buffer_reproduces`): no critic, so a policy's cost each;
# bc trains on every episode of the buffer, filtered BC on its successes.
WITNESS_ARMS = ("bc", "filtered_bc")


def done(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def trained(out: Path) -> bool:
    """Whether a lerobot-train run finished; an interrupted one's folder is removed, to be run again
    (lerobot-train refuses an existing output folder, and the dataset tools write atomically)."""
    if (out / "checkpoints" / "last" / "pretrained_model").is_dir():
        return True
    if out.exists():
        shutil.rmtree(out)
    return False


class Cell:
    """One (task, seed): its buffer, critics, policies and evaluations under ``root``."""

    def __init__(self, task: str, seed: int, cfg: dict, root: Path):
        self.task, self.seed, self.cfg, self.root = task, seed, cfg, root
        self.logs = root / "logs"

    @classmethod
    def under(cls, out: Path, task: str, seed: int, cfg: dict) -> Cell:
        """The cell of (task, seed) in the benchmark's ``--out_dir``."""
        return cls(task, seed, cfg, out / task / f"seed{seed}")

    def log(self, name: str) -> Path:
        return self.logs / f"{name}.log"

    def result(self, r: int) -> Path:
        """Round `r`'s per-episode successes of each arm: the arms it holds are recorded."""
        return self.root / f"result_r{r}.json"

    def policy(self, name: str) -> Path:
        return self.root / f"policy_{name}" / "checkpoints" / "last" / "pretrained_model"

    # ---- data ---------------------------------------------------------------------------------
    def buffer(self) -> Path:
        """Round 0: the generated mixed-quality buffer, plus the SFT policy's rollouts."""
        gen, merged = self.root / "data" / "generated", self.root / "data" / "round0"
        if not done(gen):
            noise = ",".join(str(x) for x in self.cfg["demo_noise"])
            run([bin_path("lerobot-wcm"), "make-dataset", "metaworld", f"--output_dir={gen}", "--repo_id=local/gen",
                 f"--tasks=[{self.task}]", f"--episodes_per_kind={self.cfg['episodes_per_kind']}", "--obs_type=state",
                 f"--demo_noise=[{noise}]", f"--seed={self.seed}", f"--max_steps={EPISODE_LENGTH}"], self.log("make_dataset"))
        if not done(merged):
            self.collect(self.sft(), gen, merged, self.cfg["sft_rollouts"], SFT_ROLLOUT_SEED + self.seed, "sft_rollouts")
        return merged

    def sft(self, name: str = SFT_ARM) -> Path:
        """The SFT policy: ACT on the generated successes (call `buffer` first, which generates them);
        another `name` trains another policy on that data (the `sft_data` arm)."""
        gen = self.root / "data" / "generated"
        return self.train_policy(name, gen, "local/gen", [f"--dataset.episodes={successes_flag(gen)}"], "weighted_act")

    def collect(self, policy: Path, buffer: Path, out: Path, episodes: int, seed: int, name: str) -> None:
        if not done(out):
            run([bin_path("lerobot-wcm"), "collect-rollouts", f"--policy={policy}", f"--tasks=[{self.task}]",
                 f"--episodes={episodes}", "--obs_type=state", f"--max_steps={EPISODE_LENGTH}", f"--seed={seed}",
                 "--num_envs=10", "--device=cpu", "--merge_with.repo_id=local/buffer", f"--merge_with.root={buffer}",
                 f"--output_dir={out}", "--repo_id=local/buffer"], self.log(name))  # fmt: skip

    def returns(self, buffer: Path) -> Path:
        out = buffer.with_name(buffer.name + "_returns")
        if not done(out):
            run([bin_path("lerobot-wcm"), "label-returns", "--dataset.repo_id=local/buffer", f"--dataset.root={buffer}",
                 f"--output_dir={out}", "--output_repo_id=local/returns"], self.log(f"returns_{buffer.name}"))
        return out

    # ---- critic and advantages ----------------------------------------------------------------
    def critic(self, name: str, returns: Path) -> Path:
        """The `name` critic trained on `returns`. It is named for its buffer, not its round: in round 2
        AWR and RECAP of one critic have buffers of their own rollouts, so each needs its own critic."""
        out = self.root / f"critic_{name}_on_{returns.name.removesuffix('_returns')}"
        if not trained(out):
            run([bin_path("lerobot-train"), "--reward_model.type=wcm", "--reward_model.device=cpu",
                 "--reward_model.text_encoder=null", "--reward_model.optimizer_lr=1e-3", *CRITIC_FLAGS, *CRITICS[name],
                 "--dataset.repo_id=local/returns", f"--dataset.root={returns}", f"--steps={self.cfg['critic_steps']}",
                 "--batch_size=32", "--num_workers=0", f"--log_freq={max(self.cfg['critic_steps'] // 10, 1)}",
                 f"--save_freq={self.cfg['critic_steps']}", f"--seed={self.seed}", f"--output_dir={out}",
                 f"--job_name={out.name}"], self.log(out.name))  # fmt: skip
        return out

    def advantages(self, critic: Path, returns: Path, estimator: str, normalize: str) -> Path:
        out = self.root / f"adv_{critic.name}_{estimator}_{normalize}"
        if not done(out):
            run([bin_path("lerobot-wcm"), "label-advantages", f"--critic={critic}", "--dataset.repo_id=local/returns",
                 f"--dataset.root={returns}", *ESTIMATORS[estimator], f"--normalize={normalize}", "--device=cpu",
                 f"--output_dir={out}", "--output_repo_id=local/advantages"], self.log(out.name))  # fmt: skip
        return out

    # ---- policies -----------------------------------------------------------------------------
    def train_policy(self, name: str, data: Path, repo_id: str, extra: list[str], policy_type: str) -> Path:
        out, policy = self.root / f"policy_{name}", self.policy(name)
        if not trained(out):
            steps = self.cfg["policy_steps"]
            run([bin_path("lerobot-train"), *self.init_flags(name, policy_type), *ACT_FLAGS, f"--dataset.repo_id={repo_id}",
                 f"--dataset.root={data}", *extra, f"--output_dir={out}", f"--steps={steps}", "--batch_size=64",
                 "--num_workers=0", f"--log_freq={max(steps // 10, 1)}", f"--save_freq={self.cfg.get('save_every', steps)}",
                 f"--seed={self.seed}", "--wandb.enable=false"], self.log(out.name))  # fmt: skip
        return policy

    def init_flags(self, name: str, policy_type: str) -> list[str]:
        """A fresh ACT of `policy_type`; with ``--init sft`` the loop fine-tunes instead, as the paper's
        algorithms update the policy they start from: an arm's round 1 (and any other policy but the
        SFT one) starts from the SFT policy's weights, its round r from its own round r - 1 policy."""
        if self.cfg.get("init", "scratch") == "scratch" or name == SFT_ARM:
            return [f"--policy.type={policy_type}"]
        if policy_type != "weighted_act":
            raise ValueError(f"--init sft starts every policy from the SFT policy, a weighted_act, which has no "
                             f"{policy_type} indicator: leave the RECAP arms out of --arms, or use --init scratch")  # fmt: skip
        arm, _, r = name.rpartition("_r")
        start = self.policy(f"{arm}_r{int(r) - 1}") if r.isdigit() and int(r) > 1 else self.sft()
        return [f"--policy.path={start}"]

    def evaluate(self, policy: Path, name: str) -> list[bool]:
        out = self.root / f"eval_{name}"
        info = out / "eval_info.json"
        if not info.is_file():
            n = self.cfg["eval_episodes"]
            run([bin_path("lerobot-eval"), f"--policy.path={policy}", "--policy.device=cpu", "--env.type=metaworld_wcm",
                 f"--env.task={self.task}", "--env.obs_type=state", f"--env.episode_length={EPISODE_LENGTH}",
                 f"--eval.n_episodes={n}", f"--eval.batch_size={min(10, n)}", "--eval.use_async_envs=false",
                 f"--seed={EVAL_SEED + 1000 * self.seed}", f"--output_dir={out}"], self.log(out.name))  # fmt: skip
        return [bool(s) for s in json.loads(info.read_text())["per_task"][0]["metrics"]["successes"]]

    def arm(self, arm: str, buffer: Path, choice: dict, tag: str) -> Path:
        """Train `arm` on `buffer` (unlabelled) with the frozen `choice` (estimator, normalize, beta)."""
        if arm == SFT_ARM:  # the round-0 buffer holds its rollouts
            self.buffer()
            return self.sft()
        returns = self.returns(buffer)
        if arm == "sft_data":
            return self.sft(f"{arm}_{tag}")
        if arm == "bc":
            return self.train_policy(f"{arm}_{tag}", returns, "local/returns", [], "weighted_act")
        if arm in ("filtered_bc", "filtered_rwr"):
            weights = awr_flags(choice["beta"], column="return") if arm == "filtered_rwr" else []
            return self.train_policy(f"{arm}_{tag}", returns, "local/returns", [f"--dataset.episodes={successes_flag(returns)}",
                                     *weights], "weighted_act")  # fmt: skip
        method, critic_name = split_arm(arm)
        adv = self.advantages(self.critic(critic_name, returns), returns, choice["estimator"], choice["normalize"])
        if method == "awr":
            return self.train_policy(f"{arm}_{tag}", adv, "local/advantages", awr_flags(choice["beta"]), "weighted_act")
        if method == "filtered_awr":  # the critic and advantages see every episode; the policy only the successes
            return self.train_policy(f"{arm}_{tag}", adv, "local/advantages",
                                     [f"--dataset.episodes={successes_flag(adv)}", *awr_flags(choice["beta"])], "weighted_act")  # fmt: skip
        return self.train_policy(f"{arm}_{tag}", adv, "local/advantages", ["--policy.indicator_dropout=0.3"], "recap_act")


def successes_flag(root: Path) -> str:
    """`--dataset.episodes` value: the buffer's success episodes (filtered BC)."""
    from lerobot_wcm.data.label_returns import success_episodes

    return episodes_flag(success_episodes(root))


def say(text: str) -> None:
    with _print_lock:
        print(text, flush=True)


def split_arm(arm: str) -> tuple[str, str | None]:
    """An arm's method and critic: ``filtered_awr_wcm`` is ("filtered_awr", "wcm"), ``bc`` (None)."""
    for method in ("filtered_awr", "awr", "recap"):
        if arm.startswith(f"{method}_"):
            return method, arm.removeprefix(f"{method}_")
    return arm, None


def round_arms(r: int, arms: list[str]) -> list[str]:
    """Round `r`'s arms: round 0 is the SFT policy alone, the others every arm of the grid."""
    return [SFT_ARM] if r == 0 else arms


def critic_names(arms: list[str]) -> list[str]:
    """The critics the arms use, in order, once each (the arms of one critic share it)."""
    return list(dict.fromkeys(c for c in (split_arm(a)[1] for a in arms) if c is not None))


def prepare(cell: Cell, arms: list[str]) -> None:
    """Round 1's steps that do not depend on the advantage estimator (the buffer, the critics, the BC
    arms), so that a cell need not wait idle for the development run."""
    returns = cell.returns(cell.buffer())
    for name in critic_names(arms):
        cell.critic(name, returns)
    for arm in ("bc", "filtered_bc"):
        if arm in arms:
            cell.evaluate(cell.arm(arm, cell.buffer(), {}, "r1"), f"{arm}_r1")


def run_round(cell: Cell, arms: list[str], r: int, choice: dict, jobs: int = 1) -> dict[str, list[bool]]:
    """Round `r` of every arm (round r > 1 needs round r - 1's policies; round 0 is `SFT_ARM`), `jobs`
    arms side by side; returns {arm: per-episode successes}. Arms the round's result file already holds are not run again."""
    result_file = cell.result(r)
    recorded = json.loads(result_file.read_text()) if result_file.is_file() else {}
    missing = [arm for arm in arms if arm not in recorded]
    if not missing:
        return recorded
    if r == 1:  # AWR and RECAP of one critic share its advantages: label them once, before the arms fork
        returns = cell.returns(cell.buffer())

        def label(name: str) -> Path:  # each critic writes only its own folders
            return cell.advantages(cell.critic(name, returns), returns, choice["estimator"], choice["normalize"])

        with ThreadPoolExecutor(max(jobs, 1)) as pool:
            list(pool.map(label, critic_names(missing)))

    def one(arm: str) -> list[bool]:
        buffer = cell.buffer() if r <= 1 else cell.root / "data" / f"round{r - 1}_{arm}"
        if r > 1:  # the previous round's policy collects rollouts into the previous round's buffer
            before = cell.buffer() if r == 2 else cell.root / "data" / f"round{r - 2}_{arm}"
            previous = cell.arm(arm, before, choice, f"r{r - 1}")
            cell.collect(previous, before, buffer, cell.cfg["round_rollouts"], ROUND_ROLLOUT_SEED + 10 * r + cell.seed,
                         f"rollouts_r{r}_{arm}")  # fmt: skip
        success = cell.evaluate(cell.arm(arm, buffer, choice, f"r{r}"), f"{arm}_r{r}")
        say(f"{cell.task} seed {cell.seed} round {r} {arm:<20} success {np.mean(success):.2f}")
        return success

    with ThreadPoolExecutor(max(jobs, 1)) as pool:  # each arm's later steps write only its own folders
        out = {**recorded, **dict(zip(missing, pool.map(one, missing)))}
    out = {arm: out[arm] for arm in [*arms, *(a for a in recorded if a not in arms)]}
    write_json_atomic(result_file, out)
    return out


def restore(previous: dict, settings: dict, out: Path, dev: Cell) -> None:
    """Mark what an earlier session's ``--json`` holds as done (its ``--out_dir`` may be gone): each
    cell-round's result file and the development run's selection, so that neither runs again. The
    same settings with more arms resume it too: a cell whose round-0 buffer is on disk adds the new
    arms on that buffer (paired with the recorded ones); one whose buffer is gone runs again whole."""
    if not previous:
        return
    old, new = ({k: v for k, v in s.items() if k != "arms"} for s in (previous["settings"], settings))
    # Arms may be added: the recorded ones are kept and only the new ones run (`run_round`).
    if old != new or not set(previous["settings"]["arms"]) <= set(settings["arms"]):
        raise SystemExit(
            f"The --json file holds a run with other settings ({previous['settings']}); pass another --json "
            "to start afresh, or the same flags (with more --arms, if you like) to resume it."
        )
    for task, seeds in previous["per_episode"].items():
        for seed, rounds in seeds.items():
            for r, result in rounds.items():
                result_file = Cell.under(out, task, int(seed), {}).result(int(r))
                if not result_file.is_file():
                    write_json_atomic(result_file, result)
    if previous["selection"] is not None and not (dev.root / "selection.json").is_file():
        write_json_atomic(dev.root / "selection.json", previous["selection"])


def drop_stale_rounds(cell: Cell, arms: list[str], rounds: int) -> bool:
    """Forget a partly recorded cell's results when what its unrecorded arm-rounds build on is gone
    (module docstring: retrained policies are another draw); returns whether it did.

    A cell is partly recorded when some of its rounds (round 0: the SFT policy), or some arms of a
    round, are not in its result files. The first such round r needs, for each arm it lacks, that arm's
    round r - 1 policy (the round-0 buffer, with the SFT policy, when r is 0 or 1: on disk, or rebuilt
    and found to reproduce by `buffer_reproduces`)."""
    recorded = {r: json.loads(cell.result(r).read_text()) for r in range(rounds + 1) if cell.result(r).is_file()}
    gaps = [r for r in range(rounds + 1) if any(arm not in recorded.get(r, {}) for arm in round_arms(r, arms))]
    if not recorded or not gaps:
        return False
    r = gaps[0]
    lacking = [arm for arm in round_arms(r, arms) if arm not in recorded.get(r, {})]
    if r == 0 and cell.policy(SFT_ARM).is_dir():
        return False
    if r <= 1 and ((cell.root / "data" / "round0" / "meta").is_dir() or buffer_reproduces(cell, recorded.get(1, {}))):
        return False
    if r > 1 and all(cell.policy(f"{arm}_r{r - 1}").is_dir() for arm in lacking):
        return False
    for r in recorded:
        cell.result(r).unlink()
    return True


def buffer_reproduces(cell: Cell, recorded: dict[str, list[bool]]) -> bool:
    """Rebuild a cell's gone round-0 buffer, retrain on it the critic-free arms (`WITNESS_ARMS`) that
    its round 1 records, and say whether each repeats its recorded evaluation episode for episode.
    If all do, the rebuilt buffer is taken for the recorded one, and arms added on it pair with the
    recorded arms (the rerun of sweep-into s1 reproduced all seven of its arms so). A record of one
    outcome only (0 of 50) would repeat with many other policies, so at least one must hold both."""
    witnesses = [arm for arm in WITNESS_ARMS if arm in recorded]
    if not any(len(set(recorded[arm])) == 2 for arm in witnesses):
        return False
    buffer = cell.buffer()  # rebuilt once, for every witness
    for arm in witnesses:
        success = cell.evaluate(cell.arm(arm, buffer, {}, "r1"), f"{arm}_r1")
        same = success == recorded[arm]
        say(f"{cell.task} seed {cell.seed}: the rebuilt buffer's {arm} {'repeats' if same else 'does not repeat'} "
            f"its recorded round 1 ({np.mean(success):.2f}, recorded {np.mean(recorded[arm]):.2f})")
        if not same:
            return False
    return True


def cell_order(recorded: dict, arms: list[str], rounds: int) -> int:
    """A cell's place in the queue from its recorded {round: {arm: successes}}: 0 when every arm of
    every round is recorded (it costs nothing), 1 when nothing is (fresh), 2 when only part is."""
    if all(set(round_arms(r, arms)) <= set(recorded.get(str(r), {})) for r in range(rounds + 1)):
        return 0
    return 1 if not recorded else 2


def select_estimator(cell: Cell) -> dict:
    """The development run (module docstring); returns its record, with the frozen `choice`."""
    record_file = cell.root / "selection.json"
    if record_file.is_file():
        return json.loads(record_file.read_text())
    returns = cell.returns(cell.buffer())
    critics = {name: cell.critic(name, returns) for name in CRITICS}
    # The previous benchmark's estimator, for the phase analysis (the WCM-AWR failure, tested).
    phases = {name: phase_weights(cell.advantages(critic, returns, "n10", "per_task")) for name, critic in critics.items()}

    def score(est: str, norm: str, beta: float) -> list[bool]:
        name = f"dev_awr_wcm_{est}_{norm}" + ("" if beta == 1.0 else f"_beta{beta}")
        adv = cell.advantages(critics["wcm"], returns, est, norm)
        out = cell.evaluate(cell.train_policy(name, adv, "local/advantages", awr_flags(beta), "weighted_act"), name)
        say(f"dev {cell.task}: AWR-WCM with {est}/{norm}, beta {beta}: success {np.mean(out):.2f}")
        return out

    # max() keeps the first of equal scores: the grid's order puts the simpler choice first.
    stage1 = {f"{est}/{norm}": score(est, norm, 1.0) for est in ESTIMATORS for norm in NORMALIZATIONS}
    est, norm = max(stage1, key=lambda k: np.mean(stage1[k])).split("/")
    stage2 = {str(beta): stage1[f"{est}/{norm}"] if beta == 1.0 else score(est, norm, beta) for beta in BETAS}
    beta = float(max(stage2, key=lambda k: np.mean(stage2[k])))
    record = {"task": cell.task, "seed": cell.seed,
              "stage1_estimators_at_beta1": {k: {"success_rate": float(np.mean(v)), "successes": v} for k, v in stage1.items()},
              "stage2_betas": {k: {"success_rate": float(np.mean(v)), "successes": v} for k, v in stage2.items()},
              "choice": {"estimator": est, "normalize": norm, "beta": beta}, "phases_n10": phases}  # fmt: skip
    write_json_atomic(record_file, record)
    return record


def phase_weights(adv_root: Path, bins: int = 4, column: str = ADVANTAGE_KEY) -> dict:
    """Mean advantage and AWR weight by phase (quarters of each success episode's length), as
    lerobot-train's AWR weighter gives them (standardised by the dataset's advantage stats), the
    successes' shares of frames and of weight, the effective share of frames the weights leave, and
    each episode kind and outcome's shares of frames and weight and mean standardised advantage.
    `column="return"` (on a label-returns folder) does the same for RWR's weights (AWR's
    `column: return`); the keys then name the return instead of the advantage."""
    import torch

    from lerobot_wcm.constants import EPISODE_KIND_KEY, SUCCESS_KEY
    from lerobot_wcm.evaluation.values import episode_kind_name
    from lerobot_wcm.rl.awr import AWR_DEFAULTS, awr_weights

    frames = advantage_frames(adv_root)
    if column not in frames:
        raise ValueError(f"{adv_root} has no {column!r} column: --phases_column return reads label-returns "
                         "folders, advantage reads label-advantages ones")  # fmt: skip
    stats = json.loads((adv_root / "meta" / "stats.json").read_text())[column]
    adv = np.stack(frames[column].to_numpy()).reshape(-1)
    std_adv = (adv - stats["mean"][0]) / stats["std"][0]
    frames = frames.assign(adv=adv, std_adv=std_adv, weight=awr_weights(torch.as_tensor(std_adv), **AWR_DEFAULTS).numpy(),
                           success=np.stack(frames[SUCCESS_KEY].to_numpy()).reshape(-1),
                           kind=np.stack(frames[EPISODE_KIND_KEY].to_numpy()).reshape(-1))  # fmt: skip
    ep = frames.groupby("episode_index")
    frames["phase"] = np.minimum((ep.cumcount() / ep["frame_index"].transform("size") * bins).astype(int), bins - 1)
    won = ep["success"].transform("max").astype(bool)
    wins = frames[won]
    by_phase = wins.groupby("phase")[["adv", "weight"]].mean()
    # Where the weight goes, by episode kind and outcome ("noisy/failure": failed noisy demos).
    group = [f"{episode_kind_name(int(k), int(e))}/{'success' if w else 'failure'}"
             for k, e, w in zip(frames["kind"], frames["episode_index"], won, strict=True)]  # fmt: skip
    shares = frames.groupby(group).agg(n=("weight", "size"), w=("weight", "sum"), a=("std_adv", "mean"))
    total = frames["weight"].sum()
    return {column: by_phase["adv"].tolist(), "weight": by_phase["weight"].tolist(),
            "success_weight_share": float(wins["weight"].sum() / total),
            "success_frame_share": len(wins) / len(frames),
            # Kish's effective sample size over the frames: the share of the buffer AWR in effect trains on.
            "effective_frame_share": float(total**2 / (frames["weight"] ** 2).sum() / len(frames)),
            "by_kind": {g: {"frame_share": int(n) / len(frames), "weight_share": float(w / total),
                            f"standardised_{column}": float(a)} for g, (n, w, a) in shares.iterrows()}}  # fmt: skip


def advantage_frames(adv_root: Path):
    """An advantage-labelled dataset's frames, in file order."""
    import pandas as pd

    return pd.concat(pd.read_parquet(p) for p in sorted((adv_root / "data").glob("*/*.parquet")))


def advantage_correlations(adv_roots: list[Path], column: str = ADVANTAGE_KEY) -> dict[str, float]:
    """Pearson correlation of the advantages (or `column`) of every pair of folders labelled on one buffer."""
    frames = {root: advantage_frames(root) for root in adv_roots}
    first = frames[adv_roots[0]][["episode_index", "frame_index"]].to_numpy()
    for root, f in frames.items():
        if not np.array_equal(f[["episode_index", "frame_index"]].to_numpy(), first):
            raise ValueError(f"{root} labels other frames than {adv_roots[0]}: compare folders of one buffer")
    adv = {root: np.stack(f[column].to_numpy()).reshape(-1) for root, f in frames.items()}
    return {f"{a.name} ~ {b.name}": float(np.corrcoef(adv[a], adv[b])[0, 1])
            for i, a in enumerate(adv_roots) for b in adv_roots[i + 1:]}  # fmt: skip


def screen(cell: Cell) -> dict:
    """A task's round-0 buffer (seed 0): its scripted successes and the SFT policy's success rate."""
    record = json.loads((cell.buffer() / "meta" / "wcm_rollouts.json").read_text())
    generated = json.loads((cell.root / "data" / "generated" / "meta" / "wcm_generation.json").read_text())["counts"]
    return {"task": cell.task, "sft_success": record["success_rate"],
            "generated_successes": {k: f"{v['env_successes']}/{v['episodes']}" for k, v in generated.items()}}  # fmt: skip


def report(results: dict, arms: list[str]) -> dict:
    """Per round, task and arm (and the SFT policy, round 0): success_summary over the seeds that finished."""
    table: dict = {}
    for r in sorted({r for cells in results.values() for c in cells.values() for r in c}):
        for task, cells in results.items():
            for arm in dict.fromkeys([SFT_ARM, *arms]):
                per_seed = {int(s): c[r][arm] for s, c in cells.items() if r in c and arm in c[r]}
                if per_seed:
                    table.setdefault(r, {}).setdefault(task, {})[arm] = success_summary(per_seed)
    return table


def cell_differences(results: dict, a: tuple[str, str], b: tuple[str, str]) -> dict[str, list[np.ndarray]]:
    """Per task, the per-episode success of (round, arm) `a` minus `b` in each cell that holds both.
    Tasks and seeds are sorted, so that the bootstrap's draws do not depend on the order cells finished."""
    out = {}
    for task, seeds in sorted(results.items()):
        diffs = [np.array(c[a[0]][a[1]], float) - np.array(c[b[0]][b[1]], float)
                 for _, c in sorted(seeds.items(), key=lambda kv: int(kv[0])) if a[1] in c.get(a[0], {}) and b[1] in c.get(b[0], {})]  # fmt: skip
        if diffs:
            out[task] = diffs
    return out


def paired_bootstrap(diffs: dict[str, list[np.ndarray]], rng: np.random.Generator, n_boot: int) -> dict:
    """Mean of per-episode differences, one array per cell, grouped by task, with a 95% hierarchical
    bootstrap: each task's seeds drawn with replacement (the tasks are the reported ones; the seeds
    are what varies), then each drawn cell's episode indices, shared by both sides of the pair."""
    boot = np.zeros(n_boot)
    for d in map(np.stack, diffs.values()):  # (seeds, episodes) of one task
        seeds, episodes = rng.integers(len(d), size=(n_boot, len(d), 1)), rng.integers(d.shape[1], size=(n_boot, *d.shape))
        boot += d[seeds, episodes].mean(-1).sum(-1)
    boot /= sum(len(d) for d in diffs.values())
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return {"diff": float(np.mean([x.mean() for d in diffs.values() for x in d])), "ci95": [float(lo), float(hi)],
            "p_diff_gt_0": float((boot > 0).mean()), "cells": sum(len(d) for d in diffs.values())}  # fmt: skip


def ranking(results: dict, pairs=GOAL_PAIRS + FILTERED_AWR_PAIRS, n_boot: int = 10_000, seed: int = 0) -> dict:
    """Per round and pair (a, b): success(a) - success(b) over the cells where both finished, with a
    95% paired hierarchical bootstrap interval (`paired_bootstrap`).

    Every arm of a cell is evaluated from the same reset seeds, so episode i of `a` and of `b` is a
    pair. With one seed per task the interval holds evaluation noise only.
    """
    rng = np.random.default_rng(seed)
    out: dict = {}
    for r in sorted({r for cells in results.values() for c in cells.values() for r in c}):
        for a, b in pairs:
            if cells := cell_differences(results, (r, a), (r, b)):
                out.setdefault(r, {})[f"{a} - {b}"] = paired_bootstrap(cells, rng, n_boot)
    return out


def loop_gain(results: dict, arms: list[str], n_boot: int = 10_000, seed: int = 0) -> dict:
    """Per arm and round r > 1: success(round r) - success(round r-1) over the cells where both
    rounds of the arm finished, with `paired_bootstrap`'s interval: does one more turn of the loop
    (its own rollouts merged into the buffer, critic and policy trained again) improve the policy?
    A cell's rounds are evaluated from the same reset seeds, so its episodes pair across rounds."""
    rng = np.random.default_rng(seed)
    out: dict = {}
    rounds = sorted({int(r) for cells in results.values() for c in cells.values() for r in c})
    for r in rounds[1:]:
        prev, cur = str(r - 1), str(r)
        for arm in arms:
            if cells := cell_differences(results, (cur, arm), (prev, arm)):
                out.setdefault(f"{r} - {r - 1}", {})[arm] = paired_bootstrap(cells, rng, n_boot)
    return out


def gain_over_sft(results: dict, arms: list[str], n_boot: int = 10_000, seed: int = 0) -> dict:
    """Per round r >= 1 and arm: success(arm, round r) - success(SFT policy) over the cells where both
    finished, with `paired_bootstrap`'s interval: is the post-trained policy better than the one the
    loop starts from? Every policy of a cell is evaluated from the same reset seeds."""
    rng = np.random.default_rng(seed)
    out: dict = {}
    for r in sorted({r for cells in results.values() for c in cells.values() for r in c if r != "0"}, key=int):
        for arm in arms:
            if cells := cell_differences(results, (r, arm), ("0", SFT_ARM)):
                out.setdefault(r, {})[arm] = paired_bootstrap(cells, rng, n_boot)
    return out


def markdown(payload: dict, arms: list[str]) -> str:
    """The README's tables from a results JSON: per round, each arm's success per task and pooled
    over every task and seed that finished (mean ± sample std over cells [95% Wilson over episodes])."""
    results, lines = payload["per_episode"], []

    def cell(s: dict) -> str:
        std = f" ± {s['success_std']:.2f}" if s["success_std"] is not None else ""
        lo, hi = s["wilson95"]
        return f"{s['success_mean']:.2f}{std} [{lo:.2f}, {hi:.2f}]"

    for r, tasks in sorted(payload["table"].items()):
        names = list(tasks)
        seeds = ", ".join(f"{t} {len(next(iter(tasks[t].values()))['per_seed'])}" for t in names)
        title = f"Round {r}" + (": the SFT policy the loop starts from" if r == "0" else "")
        lines += [f"\n**{title}** (seeds per task: {seeds})\n", f"| arm | {' | '.join(names)} | all tasks |",
                  "|---" * (len(names) + 2) + "|"]  # fmt: skip
        for arm in [SFT_ARM, *arms]:
            pooled = {f"{t}/{s}": c[r][arm] for t in names for s, c in results[t].items() if r in c and arm in c[r]}
            if not pooled:  # no cell recorded this arm in this round
                continue
            row = [cell(tasks[t][arm]) if arm in tasks[t] else "" for t in names]
            lines.append(f"| {arm} | {' | '.join(row)} | {cell(success_summary(pooled))} |")

    def diff_table(title: str, about: str, key: str, diffs: dict) -> list[str]:
        rows = [f"\n**{title}** ({about}; 95% paired hierarchical bootstrap)\n",
                f"| {key} | difference | 95% CI | P(> 0) | cells |", "|---|---|---|---|---|"]  # fmt: skip
        for name, d in diffs.items():
            signed = [f"{round(x, 9) + 0.0:+.3f}" for x in (d["diff"], *d["ci95"])]  # a float sum's -1e-17 is +0.000
            rows.append(f"| {name} | {signed[0]} | [{signed[1]}, {signed[2]}] | {d['p_diff_gt_0']:.2f} | {d['cells']} |")
        return rows

    for r, pairs in ranking(results).items():
        lines += diff_table(f"The goal's order, round {r}", "success difference over the cells where both arms finished",
                            "pair", pairs)  # fmt: skip
    for rounds, gains in loop_gain(results, arms).items():
        lines += diff_table(f"The loop's gain, round {rounds}",
                            "each arm's success difference over the cells where both rounds finished", "arm", gains)
    for r, gains in gain_over_sft(results, arms).items():
        lines += diff_table(f"Against the SFT policy, round {r}",
                            "each arm's success minus the SFT policy's over the cells where both finished", "arm", gains)
    return "\n".join(lines)


def plot(table: dict, phases: dict, path: Path, ranks: dict | None = None):
    """Success per task, arm and round; the goal's pairs (`ranking`) per round; the dev-task phases.
    Returns the figure, closed (a run rewrites the plot after every cell-round)."""
    from lerobot_wcm.evaluation.plots import pyplot

    plt = pyplot()
    tasks = sorted({t for r in table.values() for t in r})
    rounds = sorted(r for r in table if r != "0")  # round 0, the SFT policy, is a line to read the bars against
    step = 0.76 / max(len(rounds), 1)  # the rounds' bars of one arm side by side within its slot
    n = len(tasks) + (1 if ranks else 0) + (2 if phases else 0)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), squeeze=False)
    if ranks:
        ax = axes[0][len(tasks)]
        names = list(dict.fromkeys(name for pairs in ranks.values() for name in pairs))
        for j, (r, pairs) in enumerate(sorted(ranks.items())):
            y = np.array([names.index(name) for name in pairs]) + 0.25 * j
            diff = np.array([d["diff"] for d in pairs.values()])
            err = np.abs(np.array([d["ci95"] for d in pairs.values()]).T - diff)
            ax.errorbar(diff, y, xerr=err, fmt="o", capsize=2, label=f"round {r}")
        ax.set_yticks(np.arange(len(names)) + 0.125 * (len(ranks) - 1), names, fontsize=7)
        ax.invert_yaxis()
        ax.axvline(0, color="gray", lw=0.8)
        ax.set_xlabel("success difference (95% paired bootstrap)")
        ax.set_title("the goal's order, pair by pair", fontsize=9)
        ax.legend(fontsize=7)
    for ax, task in zip(axes[0], tasks, strict=False):
        names = list(dict.fromkeys(a for r in rounds for a in table[r].get(task, {})))  # a round may lack arms
        for j, r in enumerate(rounds):
            rows = table[r].get(task, {})
            present = [a for a in names if a in rows]
            if not present:  # another task's round: no empty bars, no legend entry
                continue
            x = np.array([names.index(a) for a in present]) + step * j
            mean = np.array([rows[a]["success_mean"] for a in present])
            lo = mean - np.array([rows[a]["wilson95"][0] for a in present])
            hi = np.array([rows[a]["wilson95"][1] for a in present]) - mean
            ax.bar(x, mean, step - 0.02, yerr=[lo, hi], capsize=2, label=f"round {r}")
        ax.set_xticks(np.arange(len(names)) + step / 2 * (len(rounds) - 1), names, rotation=60, ha="right", fontsize=7)
        if sft := table.get("0", {}).get(task, {}).get(SFT_ARM):
            ax.axhline(sft["success_mean"], color="gray", ls="--", lw=1, label="SFT policy (round 0)")
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{task} (95% Wilson)", fontsize=9)
        ax.legend(fontsize=7)
    if phases:
        for ax, key, label in zip(axes[0][-2:], ("advantage", "weight"), ("mean advantage", "mean AWR weight"), strict=True):
            for name, p in phases.items():
                ax.plot(np.arange(len(p[key])) + 1, p[key], marker="o", label=name)
            ax.set_xticks(np.arange(len(p[key])) + 1)
            ax.set_xlabel("quarter of the success episodes")
            ax.set_ylabel(f"{label} (N=10)")
            ax.set_title(f"dev task: {label} along successes", fontsize=9)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")  # the pairs' long labels would clip the figure's edge
    plt.close(fig)
    return fig


def parse_choice(text: str) -> dict:
    """``--choice EST/NORM/BETA`` as the selection records it, e.g. ``mc/per_task/1.0``."""
    est, norm, beta = text.split("/")
    return {"estimator": est, "normalize": norm, "beta": float(beta)}


def config(args: argparse.Namespace) -> dict:
    """The run's settings: the preset, with what the flags change. A flag left at its default adds
    nothing, so that a committed JSON's settings still match and it resumes."""
    changed = {"seeds": args.seeds, "policy_steps": args.policy_steps, "init": args.init if args.init != "scratch" else None}
    return {**PRESETS[args.quick], **{k: v for k, v in changed.items() if v is not None}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smoke run of every step (numbers are meaningless)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--out_dir", type=Path, default=Path("outputs/offpolicy_v2"))
    parser.add_argument("--tasks", nargs="+", default=["pick-place-v3", "sweep-into-v3", "coffee-push-v3"])
    parser.add_argument("--dev_task", default="push-v3")
    parser.add_argument("--arms", nargs="+", default=DEFAULT_ARMS, choices=ALL_ARMS)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--init", choices=["scratch", SFT_ARM], default="scratch",
                        help="train every policy from random weights, or fine-tune: round 1 from the SFT "
                             "policy, round r from the arm's round r - 1 policy (no RECAP arms)")
    parser.add_argument("--seeds", type=int, nargs="+")
    parser.add_argument("--policy_steps", type=int, help="lerobot-train steps of every policy (default: the preset's)")
    parser.add_argument("--choice", help="skip the development run: EST/NORM/BETA, e.g. n10/per_task/1.0")
    parser.add_argument("--jobs", type=int, default=2, help="cells run side by side")
    parser.add_argument("--arm_jobs", type=int, default=1, help="arms of a cell-round run side by side")
    parser.add_argument("--cells", nargs="+", metavar="TASK:SEED",
                        help="run only these of the grid's cells (the others stay as recorded)")
    parser.add_argument("--screen", nargs="+", metavar="TASK",
                        help="only build seed 0's round-0 buffer of these tasks and print its SFT policy's success")
    parser.add_argument("--markdown", action="store_true", help="print the README's tables from --json and exit")
    parser.add_argument("--phases", nargs="+", type=Path, metavar="ADV_DIR",
                        help="print the phase analysis of these advantage folders (one buffer: AWR weight by phase of the successes, by episode kind, effective share of frames) and the correlations of their advantages, and exit")  # fmt: skip
    parser.add_argument("--phases_column", default=ADVANTAGE_KEY, choices=[ADVANTAGE_KEY, RETURN_KEY],
                        help="--phases of label-returns folders: RWR's weights (the return column)")
    args = parser.parse_args()
    if args.phases:
        col = args.phases_column
        print(json.dumps({"phases": {str(d): phase_weights(d, column=col) for d in args.phases},
                          "correlations": advantage_correlations(args.phases, col)}, indent=1))  # fmt: skip
        return
    if args.markdown:
        print(markdown(json.loads(args.json.read_text()), args.arms))
        return
    if args.dev_task in args.tasks and not args.choice:
        parser.error(f"--dev_task {args.dev_task} is also a reported task: choose the estimator elsewhere")
    cfg = config(args)
    unknown = set(args.cells or ()) - {f"{t}:{s}" for s in cfg["seeds"] for t in args.tasks}
    if unknown:
        parser.error(f"--cells {sorted(unknown)} are not in the grid (--tasks x --seeds); write them as TASK:SEED")
    out = args.out_dir / ("quick" if args.quick else "full")
    start = time.perf_counter()
    results: dict[str, dict[str, dict]] = {task: {} for task in args.tasks}
    dev = Cell.under(out, args.dev_task, 0, cfg)
    if args.screen:
        with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
            rows = list(pool.map(lambda t: screen(Cell.under(out, t, 0, cfg)), args.screen))
        for row in rows:
            say(json.dumps(row))
        if args.json:
            write_json_atomic(args.json, {"rule": "kept while seed 0's SFT success is in [0.1, 0.9]", "tasks": rows})
        return

    settings = {**cfg, "arms": args.arms, "rounds": args.rounds, "tasks": args.tasks, "dev_task": args.dev_task,
                **({"choice": args.choice} if args.choice else {})}  # fmt: skip
    previous = json.loads(args.json.read_text()) if args.json and args.json.is_file() else {}
    restore(previous, settings, out, dev)
    for task in args.tasks:  # every recorded cell-round is in --json from the first write on
        for seed in cfg["seeds"]:
            for r in range(args.rounds + 1):
                f = Cell.under(out, task, seed, cfg).result(r)
                if f.is_file():
                    results[task].setdefault(str(seed), {})[str(r)] = json.loads(f.read_text())

    def write() -> None:
        table = report(results, args.arms)
        selection = json.loads((dev.root / "selection.json").read_text()) if (dev.root / "selection.json").is_file() else None
        # A selection restored from an earlier --json predates its phases_n10 record: keep that run's.
        phases = (selection or {}).get("phases_n10", previous.get("phases_dev_n10", {}))
        payload = {"settings": settings, "selection": selection, "phases_dev_n10": phases, "table": table,
                   "ranking": ranking(results), "loop_gain": loop_gain(results, args.arms),
                   "gain_over_sft": gain_over_sft(results, args.arms), "per_episode": results}  # fmt: skip
        if args.json:
            write_json_atomic(args.json, payload)
        if args.plot and table:
            plot(table, phases, args.plot, payload["ranking"])

    lock = threading.Lock()
    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
        if args.choice:
            given = parse_choice(args.choice)  # here, so that a malformed --choice fails before any job
            chosen = pool.submit(lambda: {"choice": given})
        else:
            chosen = pool.submit(select_estimator, dev)  # first, so that no cell waits on a queued job

        def cell_job(task: str, seed: int) -> None:
            cell = Cell.under(out, task, seed, cfg)
            if drop_stale_rounds(cell, args.arms, args.rounds):
                say(f"{task} seed {seed}: its recorded rounds' policies are gone; the cell runs again whole")
                with lock:
                    results[task].pop(str(seed), None)
            for r in range(args.rounds + 1):
                res = run_round(cell, round_arms(r, args.arms), r, chosen.result()["choice"], args.arm_jobs)
                with lock:
                    results[task].setdefault(str(seed), {})[str(r)] = res
                    write()

        # Cell by cell, all rounds of a cell in one job: a session that ends loses only its
        # unfinished cells, and a cell's round r + 1 finds round r's policies still on disk. Cells
        # recorded whole in --json come first (they cost nothing), then the fresh ones, then
        # those with only some rounds or arms recorded (run again whole where their policies are gone).
        recorded = previous.get("per_episode", {})

        def order(cell: tuple[int, str]) -> int:
            return cell_order(recorded.get(cell[1], {}).get(str(cell[0]), {}), args.arms, args.rounds)

        cells = sorted(((s, t) for s in cfg["seeds"] for t in args.tasks), key=order)
        if args.cells:  # the others keep what is recorded, and nothing of theirs runs
            cells = [c for c in cells if f"{c[1]}:{c[0]}" in args.cells]
        if not (dev.root / "selection.json").is_file() and not args.choice:
            # While the development run goes on, the other worker prepares the first fresh cell
            # (the steps that need no estimator).
            s, t = next(((s, t) for s, t in cells if order((s, t)) == 1), cells[0])
            pool.submit(prepare, Cell.under(out, t, s, cfg), args.arms)
        jobs = [pool.submit(cell_job, t, s) for s, t in cells]
        chosen.result()
        with lock:
            write()
        for j in jobs:
            j.result()
    table = report(results, args.arms)
    print(f"\nSuccess ({cfg['eval_episodes']} lerobot-eval episodes per seed; mean ± sample std over seeds [95% Wilson]):")
    for r, tasks in table.items():
        for task, rows in tasks.items():
            for arm, s in rows.items():
                std = f"{s['success_std']:.3f}" if s["success_std"] is not None else "n/a"
                lo, hi = s["wilson95"]
                print(f"  round {r} {task:<18} {arm:<20} {s['success_mean']:.3f} ± {std} [{lo:.3f}, {hi:.3f}]")
    print(f"Done in {time.perf_counter() - start:.0f} s.")


if __name__ == "__main__":
    main()
