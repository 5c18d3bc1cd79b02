# Ablation row B07: B6 + trainable graph.
# Paper WSADE (leaderboard): 1.4839.
# Changed from the previous row: model.net.init_args.trainable_graph = True.
# Overlay on the base config: grip fit --config configs/apolloscape_grip_pp.yaml --config THIS
# Standalone, not a chain: it sets every key in which B07 differs from the base (= B13,
# GRIP++), not from B06, so base + this file alone is the row; all else is the base's.
run:
  name: ablation_b07_trainable_graph
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    init_args:
      num_seq2seq: 1
      r: 2
data:
  rotate_p: 0.0
