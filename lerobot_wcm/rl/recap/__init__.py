"""RECAP (π*0.6): π0 / π0.5 conditioned on an advantage indicator in the prompt.

`--policy.type=recap_pi05` / `recap_pi0` train on a dataset labelled by
`lerobot-wcm label-advantages`: "Advantage: positive" or "Advantage: negative" is put into the
task text (left out with probability `indicator_dropout`, so the unconditional policy is learned
too), and at inference the policy is conditioned on positive, optionally with classifier-free
guidance (`cfg_beta`). The configuration, modeling and processor modules follow LeRobot's naming
convention, so `make_policy` and `make_pre_post_processors` find them.

`--policy.type=recap_act` is the CPU-sized variant: ACT with the indicator as a learned embedding
token in its encoder input (modeling_recap_act), trained and guided the same way.
"""
