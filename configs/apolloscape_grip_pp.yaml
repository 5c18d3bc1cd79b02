# GRIP++ as the paper gives it, on ApolloScape (by-file split), trained on this CPU.
# grip fit --config configs/apolloscape_grip_pp.yaml   (make train)
seed_everything: 0
run:
  name: apolloscape_grip_pp
  dir: runs
  loggers: [csv, wandb]
trainer:
  accelerator: auto
  devices: 1
  # beyond the paper: batch 32 over 45 epochs (the paper gives 64 and no epoch count); with
  # one Seq2Seq net below it trains in 0.8x the time of 3 nets over 28 epochs, and is better
  # on validation over 3 folds (docs/accuracy.md)
  max_epochs: 45
  log_every_n_steps: 20
  gradient_clip_val: 5.0
  enable_model_summary: true
model:
  net:
    class_path: grip_lightning.models.GripPP
    # history / future come from the prepared data's manifest, hops / max_agents from data:
    init_args:
      input: velocity
      batchnorm: true
      residual: true
      rnn: gru
      num_blocks: 3
      temporal_kernel: 3
      hidden_channels: 64
      # beyond the paper: dropout 0.3 after each graph op (the paper's 0.5), with the size
      # input below: better on 8 of 9 (fold, seed) pairs (docs/accuracy.md)
      dropout: 0.3
      decoder_residual: true
      # beyond the paper: no trainable graph. G_train is indexed by agent slot, which means
      # nothing from scene to scene; it is worse at 45 epochs (docs/ablation.md) and off
      # here chosen on validation over 3 folds and 3 seeds (docs/accuracy.md)
      trainable_graph: false
      # beyond the paper: one Seq2Seq net, the paper's 3 (B8): the nets' GRU products were
      # 2/3 of the training step; one net over 45 epochs is better on each of 3 folds than 3
      # over 28 (-0.017 val WSADE, 95 % -0.026 ... -0.008; docs/accuracy.md)
      num_seq2seq: 1
      # beyond the paper: encoder / decoder GRUs 120 wide (2r), the paper's 60: better on
      # validation over 3 folds and 3 seeds (docs/accuracy.md)
      r: 60
      # beyond the paper: the eval-time forecast averaged over the scene and its 180-degree
      # turn (chosen on validation over 3 seeds, docs/accuracy.md)
      eval_rotations: 2
      # beyond the paper: each scene turned to its axis of motion, the forecast turned back
      # (better on each of 3 folds, but its 95 % interval holds 0: docs/accuracy.md)
      canonical_frame: true
      # beyond the paper: a one-hot of ApolloScape's five agent types as input channels
      # (better on validation over 3 folds and 3 seeds; level on test, docs/accuracy.md)
      agent_types: 5
      # beyond the paper: one Transformer layer over each scene's agents after the graph-conv
      # blocks, with a learned bias from where they are (models/agent_attention.py; S2TNet's
      # idea beside the graph op): better on each of 3 folds (-0.041 val WSADE, 95 % -0.077
      # ... -0.006; docs/accuracy.md)
      attention_layers: 1
      attention_heads: 4
      # beyond the paper: each agent's length and width, log(1 + metres), as two more input
      # channels (S2TNet feeds the shape); with dropout 0.3 above: -0.021 val WSADE over 3
      # folds x 3 seeds, 95 % -0.033 ... -0.010 (docs/accuracy.md). On-line input then needs
      # `length` and `width` columns
      size_input: true
  lr: 0.001
  loss: wsade        # the per-class weighting of the official score (docs/training.md: why)
  lr_schedule: cosine
  plot_scenes: 4
data:
  data_dir: data/processed/apolloscape
  batch_size: 32
  eval_batch_size: 128
  num_workers: 0
  d_close: 10.0
  hops: 1
  graph_norm: paper
  max_agents: 120
  rotate_p: 0.5
  seed: 0
