# Ablation row B06: B5 + residual connection in the decoder.
# Paper WSADE (leaderboard): 1.5207.
# Changed from the previous row: model.net.init_args.decoder_residual = True.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B06 differs from the base (= B13,
# GRIP++), not from B05, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b06_decoder_residual
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      trainable_graph: false
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
