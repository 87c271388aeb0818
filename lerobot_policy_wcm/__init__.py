"""Discovery shim: LeRobot imports every `lerobot_policy_*` distribution; the code lives in lerobot_wcm.

This is the entry point of every LeRobot command (lerobot-train, lerobot-eval, ...): it registers the
plugin's types and applies the LeRobot 0.6.1 workarounds (`lerobot_wcm.compat`).
"""

import lerobot_wcm.critic.configuration_wcm  # noqa: F401  (registers --reward_model.type=wcm)
import lerobot_wcm.envs.metaworld  # noqa: F401  (registers --env.type=metaworld_wcm)
import lerobot_wcm.policies.openvla_oft.configuration_openvla_oft  # noqa: F401  (registers --policy.type=openvla_oft)
import lerobot_wcm.rl.recap.configuration_recap  # noqa: F401  (registers --policy.type=recap_pi05, recap_pi0)
import lerobot_wcm.rl.recap.configuration_recap_act  # noqa: F401  (registers --policy.type=recap_act)
import lerobot_wcm.rl.recap.processor_recap  # noqa: F401  (registers the RECAP processor steps saved pipelines name)
import lerobot_wcm.rl.weighted.configuration_weighted  # noqa: F401  (registers --policy.type=weighted_act)
from lerobot_wcm.compat import apply_workarounds

apply_workarounds()
