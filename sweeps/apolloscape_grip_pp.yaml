# Optuna sweep over GRIP++ on ApolloScape (by-file split): D_close, r, block counts, kernel, lr.
#   grip sweep sweeps/apolloscape_grip_pp.yaml            (make sweep)
#   grip sweep sweeps/apolloscape_grip_pp.yaml --report --out runs/apolloscape_grip_pp_sweep/report
# Each trial is a grip fit of base_config with the sampled values, in runs/<study>/trial_NNNN.
study: apolloscape_grip_pp_sweep
base_config: configs/apolloscape_grip_pp.yaml
objective:
  metric: val/wsade        # best epoch of the trial
  direction: minimize
epochs: 3                  # per trial (the base config's cosine schedule spans these)
n_trials: 12               # finished trials (complete + pruned + failed) over all workers
sampler:
  name: tpe                # tpe | random | grid
  seed: 0
  n_startup_trials: 5      # random trials before TPE models the space
pruner:
  name: median             # median | threshold | none
  n_startup_trials: 3      # trials before any pruning
  n_warmup_steps: 1        # epochs (0-based) before a trial can be pruned
# extra grip fit options for every trial: half an epoch of batches keeps 12 trials of a
# 2-core CPU under ~15 min (a screening sweep; rerun the best with the full schedule)
fit_args: ["--trainer.limit_train_batches=0.5"]
space:
  data.d_close:                    # metres; 0 = no neighbours (the paper's ablation)
    type: categorical
    choices: [0.0, 5.0, 10.0, 20.0, 30.0]
  model.net.init_args.r:           # encoder/decoder hidden = 2r
    type: categorical
    choices: [2, 4, 10, 20, 30, 40]
  model.net.init_args.num_blocks:
    type: int
    low: 1
    high: 10
  model.net.init_args.temporal_kernel:
    type: categorical
    choices: [3, 5]
  model.lr:
    type: float
    low: 3.0e-4
    high: 3.0e-3
    log: true
