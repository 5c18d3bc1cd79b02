# Ablation row B12: B11 with r = 30.
# Paper WSADE (leaderboard): 1.2803.
# Changed from the previous row: model.net.init_args.r = 30.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B12 differs from the base (= B13,
# GRIP++), not from B11, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b12_r30
  loggers: [csv]
  wandb_group: ablation
data:
  rotate_p: 0.0
