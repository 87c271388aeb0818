"""Discovery shim: LeRobot imports every `lerobot_policy_*` distribution; the code lives in lerobot_wcm."""

import lerobot_wcm.configuration_wcm  # noqa: F401  (registers --reward_model.type=wcm)
