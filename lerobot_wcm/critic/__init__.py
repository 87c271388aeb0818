"""The World Critic Model: a LeRobot reward model (`--reward_model.type=wcm`), its encoders, language
conditioning, SIGReg, streaming inference, loading and Hub card."""
