# Ablation row B13T: B13 + the transductive step: also train on the official test input's observed frames.
# Paper WSADE (leaderboard, B13 with augmentation): 1.2588.
# Changed from the previous row: data.transductive = True.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B13T differs from the base (= B13,
# GRIP++), not from B13, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b13t_grip_pp_transductive
  loggers: [csv]
  wandb_group: ablation
data:
  transductive: true
