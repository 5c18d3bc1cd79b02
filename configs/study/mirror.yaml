# Study (beyond the paper and the authors): mirror half the training scenes (x -> -x after
# the rotation), so the net also learns from reflected scenes: more varied data, where the
# held-out figures grow with the training data (docs/accuracy.md, the folds).
run:
  name: study_mirror
data:
  mirror_p: 0.5
