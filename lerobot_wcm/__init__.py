"""lerobot-wcm: the World Critic Model and the RL recipes built on it, as a LeRobot plugin.

LeRobot imports the `lerobot_policy_wcm` shim, which registers the plugin's types and applies the
LeRobot 0.6.1 workarounds of `lerobot_wcm.compat`. This top-level module stays import-free so that
the `lerobot-wcm` CLI starts fast; `WCMConfig` and `WCMRewardModel` load on first access.
"""

__version__ = "0.1.0"
__all__ = ["WCMConfig", "WCMRewardModel"]


def __getattr__(name: str):
    if name == "WCMConfig":
        from lerobot_wcm.critic.configuration_wcm import WCMConfig

        return WCMConfig
    if name == "WCMRewardModel":
        from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

        return WCMRewardModel
    raise AttributeError(f"module 'lerobot_wcm' has no attribute {name!r}")
