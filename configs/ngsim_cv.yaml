# Constant velocity on NGSIM (same data, same metrics as ngsim_grip_pp.yaml).
#   grip test --config configs/ngsim_cv.yaml [--data.score_on center]
seed_everything: 0
run:
  name: ngsim_cv
  dir: runs
  loggers: [csv]
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1
  enable_model_summary: false
model:
  net:
    class_path: grip_lightning.models.ConstantVelocity
  plot_scenes: 4
data:
  data_dir: data/processed/ngsim
  eval_batch_size: 128
  d_close: 7.62
  max_agents: 32
