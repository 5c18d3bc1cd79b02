# GRIP (the paper's ablation row B1: configs/ablation/b01_grip.yaml's switches) on NGSIM:
# positions, LSTM, 10 blocks, no BatchNorm, no decoder residual, fixed graph only, one
# Seq2Seq, r = 2; everything else (data, loss, schedule) as ngsim_grip_pp.yaml.
#   grip fit --config configs/ngsim_grip.yaml
#   grip test --config configs/ngsim_grip.yaml --ckpt_path runs/ngsim_grip/checkpoints/last.ckpt --data.score_on center
# On this 2-core CPU (US-101 subset, 1132 train scenes) one epoch (train + val) took 4.7 s
# (measured 2026-12-20, busy machine), the 30 epochs + test 2.7 min with startup.
# Expect test RMSE 11.4 / 15.2 / 19.6 / 25.2 / 29.4 m at 1..5 s (seed 0): behind standing
# still at 1 s (9.2 m), far behind constant velocity (0.84 m). Not a scale bug: its 0.2 s
# error (10.0 m) equals the RMS of the cars' positions about the scene origin (10.0 m), i.e.
# it forecasts origin + mean drift, ignoring where each car is. The cause is B1's
# absolute-position decoder (input: position with decoder_residual: false): the LSTM (hidden
# 2r = 4) must learn to copy its start position and stays at the input-blind solution;
# position_scale 150 (the authors'), batchnorm or r = 30 do not get past it (r = 30 at
# lr 1e-2, 15 epochs: val 8.8 m at 1 s).
seed_everything: 0
run:
  name: ngsim_grip
  dir: runs
  loggers: [csv]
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
      input: position
      batchnorm: false
      residual: true     # on in every ablation row (docs/ablation.md)
      rnn: lstm
      num_blocks: 10
      temporal_kernel: 3
      hidden_channels: 64
      dropout: 0.5
      decoder_residual: false
      trainable_graph: false
      num_seq2seq: 1
      r: 2
  lr: 0.001
  loss: distance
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
  rotate_p: 0.0
  seed: 0
