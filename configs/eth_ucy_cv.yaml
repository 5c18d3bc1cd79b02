# Constant velocity on ETH/UCY (biwi_eth held out), as configs/eth_ucy_grip_pp.yaml.
#   grip test --config configs/eth_ucy_cv.yaml
seed_everything: 0
run:
  name: eth_ucy_cv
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
  data_dir: data/processed/eth_ucy
  eval_batch_size: 128
  d_close: 3.0
  max_agents: 120
