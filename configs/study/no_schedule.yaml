# Study (re-decide on folds, docs/accuracy.md): Adam at a constant learning rate, as the
# paper trains, in place of the default's cosine decay (in the first config, never compared).
run:
  name: study_no_schedule
model:
  lr_schedule: none
