# Study (re-decide on folds, docs/accuracy.md): no gradient clipping, as the paper trains,
# in place of the default's clipping at norm 5 (in the first config, never compared).
run:
  name: study_no_clip
trainer:
  gradient_clip_val: null
