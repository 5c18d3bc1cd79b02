# Overlay for a leaderboard submission (make submit): the config's model trained on every
# labelled recording (train + val + test) plus the official test input's observed frames
# re-split at histories 1..5, as the authors train theirs. No split is left to select a
# checkpoint on, so the schedule is fixed (the config's max_epochs) and the final weights
# (last.ckpt) are the model. The eval-time mirror is make submit's --eval_mirror
# (SUBMIT_MIRROR in the Makefile): it helps one model and not the ensemble of five.
# Its five members are the ensemble measured on the folds and read on test (docs/accuracy.md):
# each on the default as it was then, so they keep its dropout 0.5 and no size input (the
# default's since 2026-12-25, not yet measured as members).
run:
  name: apolloscape_grip_pp_submit
  test_after_fit: false
trainer:
  limit_val_batches: 0
  num_sanity_val_steps: 0
model:
  net:
    init_args:
      dropout: 0.5
      size_input: false
data:
  train_split: train+val+test
  transductive: true
  transductive_split: submit
  transductive_history: [1, 2, 3, 4, 5]
