"""Policy improvement with a critic: AWR, RECAP, the per-sample-loss ACT, rollouts and recipes."""
