"""Native LeRobot ports of third-party VLA checkpoints."""
