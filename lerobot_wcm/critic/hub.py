"""Model cards and Hub uploads for WCM critics.

The card is rendered from `hub_cards/wcm_critic.md` (shipped inside the package as
`lerobot_wcm.hub_cards`) with YAML metadata that the Hub indexes: library, tags, dataset, and the
critic's K, λ, η, encoder and return definition. A pushed critic carries its pre- and
post-processors (`policy_preprocessor.json`, `policy_postprocessor.json` and their state files),
which `load_critic(repo_id)` needs.
"""

from __future__ import annotations

import logging
from importlib.resources import files
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import TYPE_CHECKING, Any

from huggingface_hub import HfApi, ModelCard, ModelCardData
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

if TYPE_CHECKING:
    from lerobot.rewards.pretrained import PreTrainedRewardModel

    from lerobot_wcm.critic.configuration_wcm import WCMConfig

CARD_TEMPLATE = "wcm_critic.md"
# The names lerobot-train saves and pushes its processors under, so both paths write the same files.
PREPROCESSOR_FILE = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
POSTPROCESSOR_FILE = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"


def _encoder_name(config: WCMConfig) -> str:
    if config.vision_encoder == "vla_prefix":
        frozen = "frozen" if config.freeze_vision_encoder else "trained"
        revision = f"@{config.vla_revision}" if config.vla_revision else ""
        return f"the prefix of the VLA {config.vla_path}{revision} ({frozen}, {config.vla_pooling} pooling)"
    if config.vision_encoder == "hf":
        frozen = "frozen" if config.freeze_vision_encoder else "trained"
        return f"{config.vision_pretrained_name} ({frozen})"
    return f"{config.vision_encoder} (from scratch)"


def _trunk_name(config: WCMConfig) -> str:
    if config.trunk == "hf_lm":
        if config.trunk_lora_rank > 0:
            how = f"frozen, with LoRA rank {config.trunk_lora_rank} adapters on its attention"
        else:
            how = "frozen" if config.freeze_trunk else "trained"
        return f"pretrained causal LM {config.trunk_pretrained_name} ({how}) over the K frames, projected from/to {config.dim_model}"
    if config.trunk == "frame_stack":
        return "frame stack: the K latents concatenated into an MLP"
    return f"causal transformer, {config.n_layers} layers, {config.n_heads} heads"


def render_model_card(
    config: WCMConfig, dataset_repo_id: str | None = None, repo_id: str | None = None
) -> ModelCard:
    rd = config.return_definition
    return_meta: dict[str, Any] = {}
    table = "_No return definition: this critic was not trained on a labelled dataset._"
    if rd is not None:
        return_meta = {"gamma": rd.gamma, "normalization": rd.normalization, "c_fail": rd.c_fail}
        rows = [f"| {t} | {rd.c_fail[t]:g} | {rd.raw_min[t]:g} | {rd.raw_max[t]:g} |" for t in rd.tasks]
        table = "| task | C_fail | raw min | raw max |\n|---|---|---|---|\n" + "\n".join(rows)
    card_data = ModelCardData(
        license=config.license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted({"robotics", "lerobot", "reward-model", "value-function", "wcm", *(config.tags or [])}),
        datasets=[dataset_repo_id] if dataset_repo_id else None,
        model_name="wcm",
        wcm={
            "n_obs_steps": config.n_obs_steps,
            "lambda_pred": config.lambda_pred,
            "eta_sigreg": config.eta_sigreg,
            "sigreg_on": config.sigreg_on,
            "value_head": config.value_head,
            "trunk": config.trunk,
            "encoder": _encoder_name(config),
            "text_encoder": config.text_encoder or "per-task embedding",
            "return_definition": return_meta,
        },
    )
    template = files("lerobot_wcm.hub_cards").joinpath(CARD_TEMPLATE).read_text(encoding="utf-8")
    card = ModelCard.from_template(
        card_data,
        template_str=template,
        repo_id=repo_id,
        dataset_repo_id=dataset_repo_id,
        n_obs_steps=config.n_obs_steps,
        encoder=_encoder_name(config),
        language=f"{config.text_encoder} (frozen) + adapter, cross-attention"
        if config.text_encoder
        else f"learned per-task embedding ({len(config.tasks)} tasks)",
        cameras=", ".join(config.camera_keys) or "none",
        state=", ".join(k for k in (config.state_key, config.env_state_key) if k) or "no",
        dim_model=config.dim_model,
        n_layers=config.n_layers,
        n_heads=config.n_heads,
        trunk=_trunk_name(config),
        lambda_pred=config.lambda_pred,
        eta_sigreg=config.eta_sigreg,
        sigreg_on=config.sigreg_on,
        value_head="MSE on the normalised return" if config.value_head == "mse"
        else f"categorical, {config.value_bins} bins over [-1, 1], two-hot cross-entropy; V is the expectation",
        normalization=rd.normalization if rd else "n/a",
        gamma=rd.gamma if rd else "n/a",
        return_table=table,
    )
    return card


def require_processors(critic: PreTrainedRewardModel, repo_id: str) -> None:
    """Refuse to push a critic that has no processors: `load_critic(repo_id)` could not load it."""
    # Duck-typed (WCMRewardModel.preprocessor/postprocessor): importing modeling_wcm here would
    # close an import cycle, since modeling_wcm imports this module.
    if getattr(critic, "preprocessor", None) is None or getattr(critic, "postprocessor", None) is None:
        raise ValueError(
            f"This critic has no pre/post-processors, so {repo_id!r} would hold no {PREPROCESSOR_FILE} and "
            f"load_critic({repo_id!r}) would fail. Give it the normalisation stats of the dataset it was trained "
            "on: build it with WCMRewardModel(config, dataset_stats=meta.stats) (as lerobot-train does), load it "
            "with load_critic(<training output dir>), or set `critic.preprocessor, critic.postprocessor = "
            "make_wcm_pre_post_processors(critic.config, meta.stats)` (lerobot_wcm.critic.processor_wcm)."
        )


def push_critic(critic: PreTrainedRewardModel, repo_id: str | None, train_cfg: Any = None, private: bool | None = None) -> str:
    """Upload a critic (weights, config, processors, card, and the train config if given) in one commit."""
    if not repo_id:
        raise ValueError("No repo_id to push to: pass --reward_model.repo_id=<user/name>.")
    require_processors(critic, repo_id)  # before create_repo: no empty repo on refusal
    api = HfApi()
    repo_id = api.create_repo(repo_id=repo_id, private=critic.config.private if private is None else private, exist_ok=True).repo_id
    with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        folder = Path(tmp) / "critic"
        # Weights, config, processors and README.md (see WCMRewardModel._save_pretrained).
        critic.save_pretrained(folder)
        if train_cfg is not None:
            train_cfg.save_pretrained(folder)
        info = api.upload_folder(
            repo_id=repo_id,
            repo_type="model",
            folder_path=folder,
            commit_message="Upload WCM critic: weights, config, processors and model card",
            # Covers the processors too: policy_*processor.json and their *.safetensors state files.
            allow_patterns=["*.safetensors", "*.json", "*.yaml", "*.md"],
        )
    logging.info("Critic pushed to %s", info.repo_url.url)
    return info.repo_url.url
