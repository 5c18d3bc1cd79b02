# Ablation row B13: B12 + data augmentation (random rotation) = GRIP++.
# Paper WSADE (leaderboard): 1.2588.
# Changed from the previous row: data.rotate_p = 0.5.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: B13 is the base itself (GRIP++), so only the run settings differ;
# base + this file alone is the row.
run:
  name: ablation_b13_grip_pp
  loggers: [csv]
  wandb_group: ablation
