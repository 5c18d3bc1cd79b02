# Study (docs/accuracy.md, "The authors' split points on today's default"): the authors'
# split points (split_points.yaml) over 12 epochs instead of 8: 12 x 11 x 61 = 8052 steps
# of batch 64, 1.5x the default's 5445 steps of batch 32 (45 epochs), about 2x its wall
# time. For make submit's members, which have no time limit; make train's 15 minutes do
# not fit it.
run:
  name: study_split_points_12
trainer:
  max_epochs: 12
data:
  batch_size: 64
  split_points: true
  split_min_history: 1
