# Ablation row B09: B8 with r = 4.
# Paper WSADE (leaderboard): 1.3863.
# Changed from the previous row: model.net.init_args.r = 4.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B09 differs from the base (= B13,
# GRIP++), not from B08, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b09_r4
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      r: 4
data:
  rotate_p: 0.0
