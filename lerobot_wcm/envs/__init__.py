"""LeRobot env configs the plugin registers (``--env.type=...``)."""
