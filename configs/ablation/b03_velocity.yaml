# Ablation row B03: B2 + velocity input instead of positions.
# Paper WSADE (leaderboard): 2.6679.
# Changed from the previous row: model.net.init_args.input = velocity.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B03 differs from the base (= B13,
# GRIP++), not from B02, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b03_velocity
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      rnn: lstm
      num_blocks: 10
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
