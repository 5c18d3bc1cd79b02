# Ablation row B11: B10 with r = 40.
# Paper WSADE (leaderboard): 1.3227.
# Changed from the previous row: model.net.init_args.r = 40.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B11 differs from the base (= B13,
# GRIP++), not from B10, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b11_r40
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      r: 40
data:
  rotate_p: 0.0
