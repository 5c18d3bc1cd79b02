# Study (issue 36's lever "a longer schedule for the submission model", docs/accuracy.md):
# the default's cosine schedule stretched over 70 epochs instead of 45. `make submit` is
# not held to `make train`'s 15 minutes; the default's best epochs on the folds are 39-44.
run:
  name: study_epochs_70
trainer:
  max_epochs: 70
