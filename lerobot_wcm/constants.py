"""Column names and codes shared by the generators, the labellers and the evaluation."""

# Per-frame success flag written by the generators (and by LeRobot's own recorders).
SUCCESS_KEY = "next.success"
# Columns that `label-returns` looks for when `--success_column` is not given, in order.
SUCCESS_CANDIDATES = ("next.success", "is_success", "success", "episode_success")

# Columns written by `label-returns`.
RETURN_KEY = "return"
RETURN_RAW_KEY = "return_raw"
REWARD_KEY = "reward"
EPISODE_SUCCESS_KEY = "episode_success"
# The return definition and its normalisation constants, stored next to info.json.
RETURNS_META_FILE = "meta/wcm_returns.json"

# What a generator (`make-dataset`, `collect-rollouts`) wrote: its settings and episode counts.
GENERATION_META_FILE = "meta/wcm_generation.json"

# Per-frame episode kind (an index into ALL_EPISODE_KINDS) and reset id, written by the generators
# and by `collect-rollouts`. Episodes that share a reset id start from the same reset state (a stall
# and its paired success) and must land in the same train/val split.
EPISODE_KIND_KEY = "episode_kind"
RESET_ID_KEY = "reset_id"
# The kinds the generators write, one of each per group.
EPISODE_KINDS = ("success", "near_success", "random", "stall")
# A learned policy's episode, recorded by `lerobot-wcm collect-rollouts`. Appended, so that the
# codes of the generated kinds stay what existing datasets hold.
ROLLOUT_KIND = "rollout"
# A scripted demonstration with Gaussian action noise (`make-dataset metaworld --demo_noise=[...]`):
# it succeeds slowly, barely or not at all. Appended after "rollout" for the same reason.
NOISY_KIND = "noisy"
ALL_EPISODE_KINDS = (*EPISODE_KINDS, ROLLOUT_KIND, NOISY_KIND)

# Columns written by `label-advantages`, and its record and histogram next to info.json.
VALUE_KEY = "value"
ADVANTAGE_KEY = "advantage"
POSITIVE_KEY = "advantage_positive"
ADVANTAGES_META_FILE = "meta/wcm_advantages.json"
ADVANTAGES_PLOT_FILE = "meta/wcm_advantages.png"

# `cache-latents`: the tower's record, and the latent column of a camera
# (observation.images.top -> observation.latents.top).
LATENTS_META_FILE = "meta/wcm_latents.json"
IMAGES_PREFIX = "observation.images."
LATENTS_PREFIX = "observation.latents."

# `collect-rollouts`: the success report of the rollouts in a dataset.
ROLLOUTS_META_FILE = "meta/wcm_rollouts.json"

# Non-observation columns that training batches must keep (see lerobot_wcm.compat).
TRAINING_COLUMNS = (RETURN_KEY, EPISODE_SUCCESS_KEY, VALUE_KEY, ADVANTAGE_KEY, POSITIVE_KEY)
