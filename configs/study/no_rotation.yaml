# Study: no rotation augmentation (the default turns half the training scenes by any angle).
run:
  name: study_no_rotation
data:
  rotate_p: 0.0
