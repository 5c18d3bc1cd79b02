# Constant-velocity baseline through the same pipeline (nothing to train: fit = evaluation).
seed_everything: 0
run:
  name: apolloscape_cv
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
  data_dir: data/processed/apolloscape
  eval_batch_size: 128
  d_close: 10.0
  hops: 1
