# Study (re-decide on folds, docs/accuracy.md): the paper's loss, the mean Euclidean error
# over the future steps, in place of the default's `wsade` (chosen on one test figure).
run:
  name: study_loss_distance
model:
  loss: distance
