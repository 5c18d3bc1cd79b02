# Ablation row B05: B4 with 3 graph convolution blocks instead of 10.
# Paper WSADE (leaderboard): 2.0034.
# Changed from the previous row: model.net.init_args.num_blocks = 3.
# grip ablation runs all rows (schedule short|full); alone: grip fit --config THIS
seed_everything: 0
run:
  name: ablation_b05_3_blocks
  dir: runs
  wandb: false
  wandb_group: ablation
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 45
  log_every_n_steps: 20
  gradient_clip_val: 5.0
  enable_model_summary: true
model:
  net:
    class_path: grip_lightning.models.GripPP
    init_args:
      history: 6
      future: 6
      input: velocity
      batchnorm: true
      residual: true
      rnn: gru
      num_blocks: 3
      temporal_kernel: 3
      hidden_channels: 64
      dropout: 0.5
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
      hops: 1
      max_agents: 120
  lr: 0.001
  loss: wsade
  lr_schedule: cosine
  plot_scenes: 4
data:
  data_dir: data/processed/apolloscape
  batch_size: 64
  eval_batch_size: 128
  num_workers: 0
  d_close: 10.0
  hops: 1
  graph_norm: paper
  max_agents: 120
  rotate_p: 0.0
  seed: 0
  transductive: false
