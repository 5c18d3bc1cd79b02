# Ablation row B05: B4 with 3 graph convolution blocks instead of 10.
# Paper WSADE (leaderboard): 2.0034.
# Changed from the previous row: model.net.init_args.num_blocks = 3.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B05 differs from the base (= B13,
# GRIP++), not from B04, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b05_3_blocks
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
