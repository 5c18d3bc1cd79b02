# Ablation row B04: B3 with GRU instead of LSTM.
# Paper WSADE (leaderboard): 2.0743.
# Changed from the previous row: model.net.init_args.rnn = gru.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B04 differs from the base (= B13,
# GRIP++), not from B03, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b04_gru
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      num_blocks: 10
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
