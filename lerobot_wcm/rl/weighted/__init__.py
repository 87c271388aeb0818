"""LeRobot policies given the per-sample loss that `--sample_weighting` (AWR) needs."""
