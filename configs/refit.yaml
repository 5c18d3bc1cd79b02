# Overlay: the config's final model for the held-out test split. It trains on train + val
# (every labelled recording but the test split's: 45 of ApolloScape's 53), so no split is
# left to select a checkpoint on: the schedule is fixed (the config's max_epochs) and the
# last weights are the model (last.ckpt; --run.test_after_fit true tests them). On the
# default's three validation folds the last epoch of the 45-epoch schedule is 0.0002-0.0136
# WSADE behind the best one (docs/accuracy.md): selection buys little.
#   grip fit --config configs/apolloscape_grip_pp.yaml --config configs/refit.yaml \
#     --run.test_after_fit true --seeds 0,1,2 --jobs 2
run:
  name: apolloscape_grip_pp_refit
trainer:
  limit_val_batches: 0
  num_sanity_val_steps: 0
data:
  train_split: train+val
