# Ablation row B01: GRIP as the paper describes it: positions, LSTM, 10 blocks, no BatchNorm, fixed graph only, one Seq2Seq, r = 2.
# Paper WSADE (leaderboard): 7.2352.
# The first row: every later row changes exactly one setting.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B01 differs from the base (= B13,
# GRIP++), so base + this file alone is the row; all else is the base's. Later rows do the
# same (each lists its differences from the base, not from its previous row): a chain would
# need every earlier row's file on the command line to give one row.
run:
  name: ablation_b01_grip
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      input: position
      batchnorm: false
      rnn: lstm
      num_blocks: 10
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
