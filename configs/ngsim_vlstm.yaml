# V-LSTM (the LSTM encoder-decoder on the target's own track; Deo & Trivedi's baseline) on NGSIM:
# same data and metrics as ngsim_grip_pp.yaml.
#   grip fit --config configs/ngsim_vlstm.yaml
#   grip test --config configs/ngsim_vlstm.yaml --ckpt_path runs/ngsim_vlstm/checkpoints/last.ckpt --data.score_on center
# Objective as the paper: MSE of the mean for pretrain_epochs, then the Gaussian NLL
# (docs/baselines.md). On this 2-core CPU (US-101 subset, 1132 train scenes) one epoch
# (train + val) took 4.9 s (measured, busy machine), the 30 epochs ~2.5 min + ~20 s startup.
seed_everything: 0
run:
  name: ngsim_vlstm
  dir: runs
  loggers: [csv]
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 30
  log_every_n_steps: 10
  gradient_clip_val: 10.0   # the authors' clip_grad_norm
model:
  net:
    class_path: grip_lightning.models.VLSTM
    # history / future come from the prepared data's manifest
    init_args: {}
  lr: 0.001
  loss: nll
  pretrain_epochs: 10
  lr_schedule: none
  plot_scenes: 4
data:
  data_dir: data/processed/ngsim
  batch_size: 64
  eval_batch_size: 128
  d_close: 7.62      # unused by V-LSTM (no interaction); kept = the GRIP++ data
  hops: 1
  graph_norm: paper
  max_agents: 32
  rotate_p: 0.0      # as the other NGSIM configs
  seed: 0
