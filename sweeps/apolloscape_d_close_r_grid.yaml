# A targeted grid: neighbours (D_close = 0, the paper's "no neighbours" case, vs 10 m) x r.
#   grip sweep sweeps/apolloscape_d_close_r_grid.yaml   (4 trials; run 2 shells to parallelise)
study: apolloscape_d_close_r_grid
base_config: configs/apolloscape_grip_pp.yaml
objective:
  metric: val/wsade
  direction: minimize
epochs: 6
n_trials: 4
sampler:
  name: grid
  seed: 0
pruner:
  name: none
space:
  data.d_close: {type: categorical, choices: [0.0, 10.0]}
  model.net.init_args.r: {type: categorical, choices: [4, 30]}
