# GRIP++ on NGSIM (highway protocol: 3 s history + 5 s future at 5 Hz, scenes of +-90 ft).
#   grip prepare ngsim --raw ../shared/data/ngsim_us101_subset/us101_subset.csv.gz --out data/processed
#   grip fit --config configs/ngsim_grip_pp.yaml
#   grip test --config configs/ngsim_grip_pp.yaml --ckpt_path runs/ngsim_grip_pp/checkpoints/last.ckpt --data.score_on center
# Prints RMSE at 1..5 s (all scene agents; --data.score_on center: centre vehicles only).
seed_everything: 0
run:
  name: ngsim_grip_pp
  dir: runs
  loggers: [csv, wandb]
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 30
  log_every_n_steps: 10
  gradient_clip_val: 5.0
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
      dropout: 0.5
      decoder_residual: true
      trainable_graph: true
      num_seq2seq: 3
      r: 30
  lr: 0.001
  loss: distance     # one class (vehicles): the paper's mean Euclidean error
  lr_schedule: cosine
  plot_scenes: 4
data:
  data_dir: data/processed/ngsim
  batch_size: 64
  eval_batch_size: 128
  d_close: 7.62      # 25 ft, the paper's NGSIM threshold
  hops: 1
  graph_norm: paper
  max_agents: 32
  rotate_p: 0.0      # highway: lanes run along y
  seed: 0
