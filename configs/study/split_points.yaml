# The authors' schedule (issue item 1): every training batch at each split point of its
# 12-frame window (history 1..11, the rest as future), one optimiser step each: 11 steps per
# batch. At the same number of steps as the default's 45 epochs, that is 4 epochs
# (4 x 11 x 61 = 2684 steps against 45 x 61 = 2745): run it with --trainer.max_epochs 4.
run:
  name: study_split_points
trainer:
  max_epochs: 4
data:
  split_points: true
  split_min_history: 1
