# The authors' schedule (issue item 1): every training batch at each split point of its
# 12-frame window (history 1..11, the rest as future), one optimiser step each: 11 steps per
# batch, at the authors' batch 64. At the same number of steps as the default's 45 epochs of
# batch 32 (45 x 121 = 5445 steps, since 2026-12-24), that is 8 epochs (8 x 11 x 61 = 5368;
# 5 against the 28 epochs before). The runs of 2026-12-20 in docs/accuracy.md were 4 epochs
# against the default of that day (45 epochs of batch 64: 45 x 61 = 2745 steps;
# 4 x 11 x 61 = 2684): --trainer.max_epochs 4 gives them.
run:
  name: study_split_points
trainer:
  max_epochs: 8
data:
  batch_size: 64
  split_points: true
  split_min_history: 1
