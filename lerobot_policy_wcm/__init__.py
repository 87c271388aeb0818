"""Discovery shim: LeRobot imports every `lerobot_policy_*` distribution; the code lives in lerobot_wcm."""

import lerobot_wcm.configuration_wcm  # noqa: F401  (registers --reward_model.type=wcm)
import lerobot_wcm.recap.configuration_recap  # noqa: F401  (registers --policy.type=recap_pi05, recap_pi0)
import lerobot_wcm.weighted.configuration_weighted  # noqa: F401  (registers --policy.type=weighted_act)
