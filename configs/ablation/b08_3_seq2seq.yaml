# Ablation row B08: B7 with 3 Seq2Seq instead of 1.
# Paper WSADE (leaderboard): 1.3936.
# Changed from the previous row: model.net.init_args.num_seq2seq = 3.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B08 differs from the base (= B13,
# GRIP++), not from B07, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b08_3_seq2seq
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      r: 2
data:
  rotate_p: 0.0
