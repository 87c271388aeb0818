"""The World Critic Model and its LeRobot reward-model wrapper.

WCM reads the last K frames o_{t-K+1..t} and the instruction. Each frame is encoded on its own
(z) and conditioned on the instruction; a causal trunk over the K-window (`critic/trunk.py`) gives h, and
the value head reads h at the window's last position only, so V never depends on the action. The
world head predicts the next latent from h and the action as a gated-FiLM residual,
z_{t+1} = z_t + Δ(h_t, a_t).

Training samples are chunks: K-1 frames of history, L = chunk_size consecutive target frames
and one more frame (the last target's successor). Every frame of the chunk is encoded once, the
latents are unfolded into one K-window per frame, and the losses apply wherever their target
exists: the value at all L+1 windows (the successor's window included), the world prediction at
the L windows that have a successor. Each target's value therefore equals what the critic
computes on that frame's own K-window at inference; `tests/test_chunked.py` checks this. Positions inside a window are counted
from the first frame that exists (padding at an episode start is masked out of the attention).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from lerobot.rewards.pretrained import PreTrainedRewardModel
from torch import Tensor, nn

from lerobot_wcm.constants import RETURN_KEY, RETURNS_META_FILE
from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.encoders import ObservationEncoder
from lerobot_wcm.critic.inputs import check_frames
from lerobot_wcm.critic.language import TextConditioner
from lerobot_wcm.critic.sigreg import SIGReg
from lerobot_wcm.critic.trunk import allowed_attention, frame_positions, make_trunk
from lerobot_wcm.critic.value_head import ValueHead
from lerobot_wcm.data.latents import apply_latent_cache, check_latent_cache
from lerobot_wcm.data.returns import read_return_definition

logger = logging.getLogger(__name__)


@dataclass
class WCMOutput:
    """One forward pass over T frames, i.e. W = T - K + 1 windows. B samples, D latent size."""

    value: Tensor  # [B, W]; value[:, w] is V of the window ending at frame K-1+w
    h: Tensor  # [B, W, D] trunk output at each window's last position
    z: Tensor  # [B, T, D] frame latents
    z_pred: Tensor | None = None  # [B, W-1, D] predicted next latents (needs actions)
    z_target: Tensor | None = None  # [B, W-1, D] encoded next frames, detached
    loss: Tensor | None = None
    loss_value: Tensor | None = None
    loss_pred: Tensor | None = None
    loss_sigreg: Tensor | None = None


class GatedFiLMBlock(nn.Module):
    """hidden <- hidden + sigmoid(gate) * MLP(LN(hidden) * (1 + scale) + shift), all from the action."""

    def __init__(self, dim: int, cond_dim: int, gate_bias: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.film = nn.Linear(cond_dim, 3 * dim)
        # The action reaches every block from the first step; the closed gates and the zero
        # output layer of WorldHead are what make training start at "next = current".
        nn.init.zeros_(self.film.bias)
        self.film.bias.data[2 * dim :] = gate_bias
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, hidden: Tensor, cond: Tensor) -> Tensor:
        shift, scale, gate = self.film(cond).chunk(3, dim=-1)
        return hidden + torch.sigmoid(gate) * self.mlp(self.norm(hidden) * (1 + scale) + shift)


class WorldHead(nn.Module):
    """ẑ_{t+1} = z_t + Δ(h_t, a_t); Δ's output layer starts at zero, so training starts at identity."""

    def __init__(self, dim: int, action_dim: int, action_hidden: int, n_blocks: int, gate_bias: float):
        super().__init__()
        self.action_encoder = nn.Sequential(
            nn.Linear(action_dim, action_hidden), nn.GELU(), nn.Linear(action_hidden, action_hidden)
        )
        self.inp = nn.Linear(dim, dim)
        self.blocks = nn.ModuleList(GatedFiLMBlock(dim, action_hidden, gate_bias) for _ in range(n_blocks))
        self.out_norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: Tensor, h: Tensor, action: Tensor) -> Tensor:
        cond = self.action_encoder(action)
        hidden = self.inp(h)
        for block in self.blocks:
            hidden = block(hidden, cond)
        return z + self.out(self.out_norm(hidden))


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


class WorldCriticModel(nn.Module):
    """Encoder + language + causal trunk + value head + world head, and the three losses."""

    def __init__(self, config: WCMConfig):
        super().__init__()
        self.config = config
        dim = config.dim_model
        self.obs_encoder = ObservationEncoder(config)
        # A VLA prefix already holds the instruction.
        self.language = None if config.vision_encoder == "vla_prefix" else TextConditioner(config)
        # transformer / frame_stack / hf_lm (lerobot_wcm.critic.trunk); hf_lm has no pos_embedding.
        self.pos_embedding, self.trunk, self.trunk_norm = make_trunk(config)
        self.value_head = ValueHead(dim, config.value_hidden_dim, config.value_head, config.value_bins)
        self.world_head = WorldHead(
            dim, config.action_dim, config.action_hidden_dim, config.world_n_blocks, config.world_gate_bias_init
        )
        self.sigreg = SIGReg(config.sigreg_num_directions, config.sigreg_num_knots, config.sigreg_t_max)

    def encode(self, obs: dict[str, Tensor], tasks: list[str]) -> tuple[Tensor, Tensor]:
        """Frame latents z [B, T, D] and their language-conditioned version, frame by frame."""
        z = self.obs_encoder(obs, tasks)
        return z, z if self.language is None else self.language(z, tasks)

    def trunk_windows(self, x: Tensor, valid: Tensor) -> Tensor:
        """h at the last position of every K-window of x [B, T, D]: [B, W, D]."""
        k = self.config.n_obs_steps
        b, t, d = x.shape
        xw = x.unfold(1, k, 1).permute(0, 1, 3, 2).reshape(-1, k, d)  # [B*W, K, D]
        vw = valid.unfold(1, k, 1).reshape(-1, k)  # [B*W, K]
        if self.config.trunk == "frame_stack":
            h = self.trunk_norm(self.trunk((xw * vw[..., None]).flatten(1)))
            return h.view(b, t - k + 1, d)
        if self.config.trunk == "hf_lm":  # the same positions and mask, inside HFLMTrunk
            return self.trunk_norm(self.trunk(xw, vw)).view(b, t - k + 1, d)
        xw = xw + self.pos_embedding(frame_positions(vw))
        # Causal attention over frames that exist; a padded query still sees itself so that no
        # row is fully masked (its output is never used in a loss or a value).
        allowed = allowed_attention(vw)  # [B*W, K(query), K(key)]
        attn_mask = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill(~allowed, float("-inf"))
        attn_mask = attn_mask.repeat_interleave(self.config.n_heads, dim=0)
        h = self.trunk_norm(self.trunk(xw, mask=attn_mask))[:, -1]
        return h.view(b, t - k + 1, d)

    def forward(
        self,
        obs: dict[str, Tensor],
        tasks: list[str],
        valid: Tensor,
        action: Tensor | None = None,
        action_valid: Tensor | None = None,
        returns: Tensor | None = None,
        sigreg_seed: int = 0,
    ) -> WCMOutput:
        """Run the critic on every K-window of T >= K frames.

        Args:
            obs: observation tensors shaped [B, T, ...].
            tasks: one instruction per sample.
            valid: [B, T] bool, False where LeRobot padded across an episode boundary.
            action: [B, >=T-1, A] actions aligned with the frames (a_f taken at frame f); the
                world head predicts frame f+1 for the last frame f of every window but the last.
            action_valid: [B, >=T-1] bool.
            returns: [B, W] normalised returns of the windows' last frames; with it, losses are computed.
        """
        k = self.config.n_obs_steps
        z, x = self.encode(obs, tasks)
        t = z.shape[1]
        h = self.trunk_windows(x, valid)
        head_out = self.value_head.outputs(h)
        out = WCMOutput(value=self.value_head.expectation(head_out), h=h, z=z)
        last = slice(k - 1, t - 1)  # last frames of the windows that have a successor in the batch
        if action is not None and t > k:
            out.z_pred = self.world_head(z[:, last], h[:, :-1], action[:, last])
            out.z_target = z[:, k:].detach()
        if returns is None:
            return out

        value_valid = valid[:, k - 1 :]
        out.loss_value = _masked_mean(self.value_head.loss(head_out, out.value, returns), value_valid)
        loss = out.loss_value
        if self.config.lambda_pred > 0:
            if out.z_pred is None:
                raise ValueError("lambda_pred > 0 needs the actions and the next frame in the batch.")
            pred_valid = valid[:, last] & valid[:, k:]
            if action_valid is not None:
                pred_valid = pred_valid & action_valid[:, last]
            out.loss_pred = _masked_mean((out.z_pred - out.z_target).square().mean(-1), pred_valid)
            loss = loss + self.config.lambda_pred * out.loss_pred
        if self.config.eta_sigreg > 0:
            target, mask = (z, valid) if self.config.sigreg_on == "z" else (h, value_valid)
            gen = torch.Generator(device=target.device).manual_seed(sigreg_seed)
            out.loss_sigreg = self.sigreg(target.transpose(0, 1), mask.transpose(0, 1), generator=gen)
            loss = loss + self.config.eta_sigreg * out.loss_sigreg
        out.loss = loss
        return out


class WCMRewardModel(PreTrainedRewardModel):
    """LeRobot reward model `wcm`: train with `lerobot-train --reward_model.type=wcm`."""

    config_class = WCMConfig
    name = "wcm"

    def __init__(self, config: WCMConfig, dataset_stats: Any = None, dataset_meta: Any = None, **kwargs: Any):
        super().__init__(config)
        if dataset_meta is not None:
            fill_config_from_dataset(config, dataset_meta)
        config.validate_features()
        self.model = WorldCriticModel(config)
        if config.vision_encoder == "vla_prefix":
            check_vla_fingerprint(config, self.model.obs_encoder.encoder.backbone)
        if dataset_meta is not None and config.latent_features:
            check_latent_cache(self.model.obs_encoder.encoder.backbone, dataset_meta)
        self._init_return_tables()
        self.register_buffer("_step", torch.zeros((), dtype=torch.long), persistent=False)
        # The critic keeps the processors it was trained with, so that every save (checkpoints,
        # push_to_hub, push_critic) writes them next to the weights and `load_critic(repo_id)`
        # finds them. lerobot-train passes the same stats to make_reward_pre_post_processors, so
        # these equal the processors it then writes and pushes over them (no conflict).
        # Without stats (a critic built in Python) there are none, and pushing refuses.
        from lerobot.processor import PolicyProcessorPipeline

        from lerobot_wcm.critic.processor_wcm import make_wcm_pre_post_processors

        self.preprocessor: PolicyProcessorPipeline | None = None
        self.postprocessor: PolicyProcessorPipeline | None = None
        stats = dataset_stats if dataset_stats is not None else getattr(dataset_meta, "stats", None)
        if stats is not None:
            self.preprocessor, self.postprocessor = make_wcm_pre_post_processors(config, stats)

    def _init_return_tables(self) -> None:
        rd = self.config.return_definition
        tasks = rd.tasks if rd is not None else []
        self._return_task_row = {t: i for i, t in enumerate(tasks)}
        ab = [rd.scale_offset(t) for t in tasks] if rd is not None else []
        table = torch.tensor(ab, dtype=torch.float32).reshape(-1, 2)
        self.register_buffer("_return_ab", table, persistent=False)

    # ---- batch plumbing -------------------------------------------------------------------
    def _prepare(self, batch: dict[str, Any]) -> tuple[dict[str, Tensor], list[str], Tensor]:
        """Observations with a time axis [B, T, ...], the task strings, and the validity mask."""
        k = self.config.n_obs_steps
        obs: dict[str, Tensor] = {}
        keys = self.config.observation_keys
        latent_columns = list((self.config.latent_features or {}).values())
        if self.model.obs_encoder.cached(batch):  # a latent-cache training batch: features, not images
            keys = [*latent_columns, *[k for k in keys if k not in self.config.camera_keys]]
        for key in keys:
            # The feature's own shape (from input_features), or the frozen encoder's feature size.
            shape = (self._latent_dim(),) if key in latent_columns else None
            if key not in batch:
                raise KeyError(
                    f"Batch has no {key!r}; this critic reads {self.config.observation_keys}. "
                    "Check the dataset's features against the critic's config (input_features)."
                )
            # Shape, dtype and pixel scale against what the critic was trained on; uint8 -> [0, 1].
            x = check_frames(self.config, key, batch[key], shape)
            feature_ndim = len(shape or self.config.input_features[key].shape)
            if x.dim() == feature_ndim + 1:  # [B, ...]: one frame per sample
                x = x.unsqueeze(1)
            if x.dim() != feature_ndim + 2 or x.shape[1] < k:
                raise ValueError(
                    f"{key} has shape {tuple(x.shape)}; expected [B, T >= K={k}, "
                    f"<{feature_ndim} feature dims>] (frames oldest first)."
                )
            obs[key] = x
        lengths = {key: x.shape[1] for key, x in obs.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"Observation keys have different numbers of frames: {lengths}.")
        t = next(iter(obs.values())).shape[1]
        b = next(iter(obs.values())).shape[0]
        pad = next((batch[f"{key}_is_pad"] for key in obs if f"{key}_is_pad" in batch), None)
        valid = torch.ones(b, t, dtype=torch.bool, device=obs[next(iter(obs))].device) if pad is None else ~pad.bool()
        if valid.shape != (b, t):
            raise ValueError(f"padding mask has shape {tuple(valid.shape)}, expected {(b, t)}")
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError("Batch has no 'task' (the language instruction, one string per sample).")
        if isinstance(tasks, str):
            tasks = [tasks] * b
        return obs, list(tasks), valid

    def _latent_dim(self) -> int:
        """Feature size of the frozen encoder, i.e. of a cached-latent column `observation.latents.*`."""
        return int(self.model.obs_encoder.encoder.feature_dim)

    def window_returns(self, returns_t: Tensor, tasks: list[str], n_windows: int) -> Tensor:
        """Normalised returns G_{t+n}, n = 0..W-1, of the windows' last frames, from G_t alone.

        LeRobot windows only observation/action/reward keys, so `return` arrives for the sample's
        own frame t. Every step before an episode's last has r = -1, hence G_{t+1} = (G_t + 1) / γ
        on the raw scale wherever t+1 exists: undo the normalisation, step forward in closed form,
        normalise again. Frames past the episode end are padding, masked by the caller.
        """
        rd = self.config.return_definition
        if rd is None:
            raise ValueError(
                "This critic has no return definition. Label the dataset with `lerobot-wcm label-returns` "
                "and train on the labelled copy."
            )
        unknown = sorted({t for t in tasks if t not in self._return_task_row})
        if unknown:
            raise KeyError(f"Tasks {unknown} have no return constants; known: {rd.tasks}.")
        rows = torch.tensor([self._return_task_row[t] for t in tasks], device=returns_t.device)
        a, b = self._return_ab[rows, 0].double(), self._return_ab[rows, 1].double()
        raw_t = (returns_t.double() - b) / a
        n = torch.arange(n_windows, device=returns_t.device, dtype=torch.float64)
        g = rd.gamma
        inv = g**-n
        offset = n if g == 1.0 else (inv - 1) / (1 - g)
        raw = inv * raw_t[:, None] + offset
        return (a[:, None] * raw + b[:, None]).to(returns_t.dtype)

    def _run(self, batch: dict[str, Any], with_losses: bool) -> WCMOutput:
        obs, tasks, valid = self._prepare(batch)
        # The value never reads the action, so inference ignores it (a dataset item's action is
        # often for the current frame only).
        action = batch.get("action") if with_losses else None
        action_valid = None
        if action is not None:
            if action.dim() == 2:
                action = action.unsqueeze(1)
            if "action_is_pad" in batch:
                action_valid = ~batch["action_is_pad"].bool()
            if action.shape[1] < valid.shape[1] - 1:
                raise ValueError(
                    f"action has {action.shape[1]} steps for {valid.shape[1]} frames; expected one action per "
                    "frame but the last (a_f taken at frame f)."
                )
        returns = None
        if with_losses:
            if RETURN_KEY not in batch:
                raise KeyError(
                    f"Batch has no {RETURN_KEY!r} column. Train on a dataset labelled with "
                    "`lerobot-wcm label-returns` (and make sure lerobot_wcm is imported so the column "
                    "survives LeRobot's preprocessor)."
                )
            returns_t = batch[RETURN_KEY].reshape(-1).float()
            if not torch.isfinite(returns_t).all():
                raise ValueError("The `return` column holds NaN or inf values; relabel the dataset.")
            returns = self.window_returns(returns_t, tasks, valid.shape[1] - self.config.n_obs_steps + 1)
        seed = int(self._step.item())
        return self.model(obs, tasks, valid, action, action_valid, returns, sigreg_seed=seed)

    # ---- LeRobot API ----------------------------------------------------------------------
    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, Any]]:
        out = self._run(batch, with_losses=True)
        if not torch.isfinite(out.loss):
            bad = [k for k, v in batch.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
            raise FloatingPointError(f"WCM loss is not finite; batch keys with NaN/inf: {bad or 'none (model diverged)'}")
        if self.training:
            self._step += 1
        logs = {"loss_value": out.loss_value.item()}
        if out.loss_pred is not None:
            logs["loss_pred"] = out.loss_pred.item()
        if out.loss_sigreg is not None:
            logs["loss_sigreg"] = out.loss_sigreg.item()
        return out.loss, logs

    @torch.no_grad()
    def compute_reward(self, batch: dict[str, Any]) -> Tensor:
        """V_t for each sample (normalised return space, [-1, 1]) from its K-frame history.

        t is the frame at position K-1 of the batch's frames: the last one of an inference
        window of K frames, the sample's own frame in a training chunk. Each observation must have
        its `input_features` shape; images may be uint8 (0..255) or float in [0, 1]
        (`lerobot_wcm.critic.inputs.check_frames`).
        """
        return self._run(batch, with_losses=False).value[:, 0]

    @torch.no_grad()
    def compute_value_distribution(
        self, batch: dict[str, Any], quantiles: tuple[float, ...] = (0.1, 0.5, 0.9)
    ) -> dict[str, Tensor]:
        """V_t and how sure a categorical critic is of it, for the same frame t as compute_reward.

        Returns `value` [B] (exactly compute_reward's), `entropy` [B] (nats of the distribution
        over the `value_bins` bins, in [0, log(value_bins)]) and `quantiles` [B, len(quantiles)]
        (support values, `ValueHead.quantiles`). Needs `value_head=categorical`.
        """
        head = self.model.value_head
        head.check_categorical("compute_value_distribution")
        out = self._run(batch, with_losses=False)
        logits = head.outputs(out.h[:, 0])
        return {
            "value": out.value[:, 0],
            "entropy": head.entropy(logits),
            "quantiles": head.quantiles(logits, quantiles),
        }

    def get_optim_params(self) -> Any:
        return [p for p in self.parameters() if p.requires_grad]

    # ---- checkpoints and the Hub ------------------------------------------------------------
    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        # The base class loads non-strictly and only logs missing keys, which silently yields
        # a random critic when the checkpoint and config disagree. Refuse instead.
        from safetensors import safe_open
        from safetensors.torch import load_model

        with safe_open(model_file, framework="pt") as f:
            saved = {k: f.get_slice(k).get_shape() for k in f.keys()}  # noqa: SIM118
        expected = {k: list(v.shape) for k, v in model.state_dict().items()}
        missing = sorted(set(expected) - set(saved))
        unexpected = sorted(set(saved) - set(expected))
        shapes = sorted(k for k in set(saved) & set(expected) if list(saved[k]) != expected[k])
        if missing or unexpected or shapes:
            raise ValueError(
                f"Checkpoint {model_file} does not match the critic's config: missing={missing[:5]}, "
                f"unexpected={unexpected[:5]}, shape mismatch={shapes[:5]}. Load it with the config saved "
                "next to it (do not override architecture fields)."
            )
        from lerobot.utils.device_utils import resolve_safetensors_device

        load_model(model, model_file, strict=True, device=resolve_safetensors_device(map_location))
        return model

    def _save_pretrained(self, save_directory: Path) -> None:
        # Every saved critic (checkpoints included) carries its processors and model card, so
        # `push_to_hub` (HubMixin: save_pretrained + upload_folder) and push_critic upload
        # everything `load_critic(repo_id)` needs. In a lerobot-train checkpoint, save_checkpoint
        # then writes its own (equal) processors over these.
        from lerobot_wcm.critic.hub import POSTPROCESSOR_FILE, PREPROCESSOR_FILE, render_model_card

        super()._save_pretrained(save_directory)
        # An explicit file name: load_critic looks for these names whatever the pipelines are called.
        if self.preprocessor is not None:
            self.preprocessor.save_pretrained(save_directory, config_filename=PREPROCESSOR_FILE)
        if self.postprocessor is not None:
            self.postprocessor.save_pretrained(save_directory, config_filename=POSTPROCESSOR_FILE)
        card = render_model_card(self.config, self.config.dataset_repo_id, self.config.repo_id)
        card.save(str(Path(save_directory) / "README.md"))

    def push_to_hub(self, repo_id: str, **kwargs: Any) -> Any:
        """HubMixin.push_to_hub (save_pretrained + upload_folder), refused for a critic without processors."""
        from lerobot_wcm.critic.hub import require_processors

        require_processors(self, repo_id)  # before HubMixin creates the repo
        return super().push_to_hub(repo_id, **kwargs)

    def push_model_to_hub(self, cfg: Any, state_dict: Any = None, dataset_meta: Any = None, **kwargs: Any) -> None:
        # LeRobot 0.6.1's lerobot-train calls push_model_to_hub(cfg, state_dict=..., dataset_meta=...)
        # but PreTrainedRewardModel.push_model_to_hub takes only cfg (a TypeError at the end of
        # training). This override accepts both. The state dict is only needed under FSDP, which
        # a critic of this size never uses. push_critic uploads the critic's processors too;
        # lerobot-train's own preprocessor/postprocessor.push_to_hub that follow re-upload equal files.
        from lerobot_wcm.critic.hub import push_critic

        push_critic(self, repo_id=self.config.repo_id, train_cfg=cfg)

    def generate_model_card(self, *args: Any, **kwargs: Any):
        from lerobot_wcm.critic.hub import render_model_card

        return render_model_card(self.config, self.config.dataset_repo_id, self.config.repo_id)


def check_vla_fingerprint(config: WCMConfig, prefix: Any) -> None:
    """Record the VLA a new critic reads; refuse one that no longer gives the same features."""
    if not prefix.frozen:
        return  # a trained prefix's weights are in the critic's own checkpoint
    fingerprint = prefix.fingerprint()
    if config.vla_fingerprint is None:
        config.vla_fingerprint = fingerprint
    elif config.vla_fingerprint != fingerprint:
        raise ValueError(
            f"This critic was trained on the VLA prefix with fingerprint {config.vla_fingerprint[:12]}, but "
            f"{config.vla_path!r} (revision {config.vla_revision}) now gives {fingerprint[:12]}: other weights or "
            "preprocessing. Pin --reward_model.vla_revision to the one it was trained on, or retrain the critic."
        )


def fill_config_from_dataset(config: WCMConfig, dataset_meta: Any) -> None:
    """Fill what a fresh critic learns from its dataset: features, tasks, return constants."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    if not config.input_features:
        config.input_features = dataset_to_policy_features(dataset_meta.features)
        apply_latent_cache(config, dataset_meta)
    if config.dataset_repo_id is None:
        config.dataset_repo_id = dataset_meta.repo_id
    if not config.tasks and dataset_meta.tasks is not None:
        config.tasks = sorted(str(t) for t in dataset_meta.tasks.index)
    if config.return_definition is None:
        config.return_definition = read_return_definition(dataset_meta.root)
        if config.return_definition is None:
            logger.warning("Dataset at %s has no %s: it cannot be used for training.", dataset_meta.root, RETURNS_META_FILE)
