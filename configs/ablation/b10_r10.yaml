# Ablation row B10: B9 with r = 10.
# Paper WSADE (leaderboard): 1.3245.
# Changed from the previous row: model.net.init_args.r = 10.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B10 differs from the base (= B13,
# GRIP++), not from B09, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b10_r10
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      r: 10
data:
  rotate_p: 0.0
