# CS-LSTM (Deo & Trivedi, CVPR-W 2018) on NGSIM: same data and metrics as ngsim_grip_pp.yaml.
#   grip fit --config configs/ngsim_cslstm.yaml
#   grip test --config configs/ngsim_cslstm.yaml --ckpt_path runs/ngsim_cslstm/checkpoints/last.ckpt --data.score_on center
# Objective as the paper: MSE of the mean for pretrain_epochs, then the Gaussian NLL
# (docs/baselines.md). On this 2-core CPU (US-101 subset, 1132 train scenes) one epoch
# (train + val) took 5.7 s (measured, busy machine), the 30 epochs ~3 min + ~20 s startup.
seed_everything: 0
run:
  name: ngsim_cslstm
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
    class_path: grip_lightning.models.CSLSTM
    # history / future come from the prepared data's manifest
    init_args:
      maneuvers: false
      grid_lanes: offset   # lane_id: the data's lane column (neighbours' lanes by id)
  lr: 0.001
  loss: nll
  pretrain_epochs: 10
  lr_schedule: none
  plot_scenes: 4
data:
  data_dir: data/processed/ngsim
  batch_size: 64
  eval_batch_size: 128
  d_close: 7.62      # unused by CS-LSTM (it builds its own grid); kept = the GRIP++ data
  hops: 1
  graph_norm: paper
  max_agents: 32
  rotate_p: 0.0      # the grid needs the road along +y
  seed: 0
