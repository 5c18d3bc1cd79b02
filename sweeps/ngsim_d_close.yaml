# The paper's D_close comparison on NGSIM (Fig. "Comparison among various D_close values"):
# GRIP++ with no neighbours (0), 25 ft (7.62 m, the paper's default) and 50 ft (15.24 m),
# each trained with seeds 0, 1, 2 (the trial's value: mean of the seeds' best epochs).
#   grip prepare ngsim --raw ../shared/data/ngsim_us101_subset/us101_subset.csv.gz --out data/processed
#   OMP_NUM_THREADS=1 grip sweep sweeps/ngsim_d_close.yaml            (3 trials x 3 seeds)
#   grip sweep sweeps/ngsim_d_close.yaml --report --out runs/ngsim_d_close/report
# Schedule: 20 epochs per run (the base config's cosine schedule spans them), 100-200 s per run
# on one core of the 2-core dev machine, 28 min for the 9 runs (docs/sweeps.md); the config trains 30.
study: ngsim_d_close
base_config: configs/ngsim_grip_pp.yaml
objective:
  metric: val/rmse_5s      # RMSE at 5 s on the val split, best epoch of each run
  direction: minimize
epochs: 20
n_trials: 3
seeds: [0, 1, 2]
sampler:
  name: grid
  seed: 0
pruner:
  name: none               # every run trains its whole schedule: a comparison, not a search
runs_dir: runs
# no val-scene figures per epoch (time), CSV logs only (no wandb login needed)
fit_args: ["--model.plot_scenes=0", "--run.loggers=[csv]"]
space:
  data.d_close: {type: categorical, choices: [0.0, 7.62, 15.24]}   # metres: 0, 25, 50 ft
