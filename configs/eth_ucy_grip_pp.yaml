# GRIP++ on ETH/UCY pedestrians (8 observed + 12 future at 2.5 Hz), leave-one-scene-out with
# biwi_eth held out:
#   grip prepare table --name eth_ucy --raw ../shared/data/eth_ucy/*.txt --frame 0 --agent 1 \
#     --x 2 --y 3 --units m --dt 0.4 --history 8 --future 12 --split leave-one-out \
#     --test_source biwi_eth --default_type 3 --out data/processed
#   grip fit --config configs/eth_ucy_grip_pp.yaml     (ADE/FDE = ade_pedestrian/fde_pedestrian)
seed_everything: 0
run:
  name: eth_ucy_grip_pp
  dir: runs
  loggers: [csv, wandb]
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 12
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
  loss: distance
  lr_schedule: cosine
  plot_scenes: 4
data:
  data_dir: data/processed/eth_ucy
  batch_size: 64
  eval_batch_size: 128
  d_close: 3.0       # metres: pedestrians interact at short range
  hops: 1
  graph_norm: paper
  max_agents: 120
  rotate_p: 0.5
  seed: 0
