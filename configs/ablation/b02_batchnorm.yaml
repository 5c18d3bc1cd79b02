# Ablation row B02: B1 + BatchNorm in the graph convolution blocks.
# Paper WSADE (leaderboard): 6.9971.
# Changed from the previous row: model.net.init_args.batchnorm = True.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B02 differs from the base (= B13,
# GRIP++), not from B01, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b02_batchnorm
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      input: position
      rnn: lstm
      num_blocks: 10
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
