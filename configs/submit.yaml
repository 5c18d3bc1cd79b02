# Overlay for a leaderboard submission (make submit): the config's model trained on every
# labelled recording (train + val + test) plus the official test input's observed frames
# re-split at histories 1..5, as the authors train theirs. No split is left to select a
# checkpoint on, so the schedule is fixed (the config's max_epochs) and the final weights
# (last.ckpt) are the model. The eval-time mirror is make submit's --eval_mirror
# (SUBMIT_MIRROR in the Makefile): it helps one model and not the ensemble of five.
# It sets no model setting: each of the five members is the config's net with its study
# overlay, as measured on the folds (docs/accuracy.md, section 3).
run:
  name: apolloscape_grip_pp_submit
  test_after_fit: false
trainer:
  limit_val_batches: 0
  num_sanity_val_steps: 0
data:
  train_split: train+val+test
  transductive: true
  transductive_split: submit
  transductive_history: [1, 2, 3, 4, 5]
