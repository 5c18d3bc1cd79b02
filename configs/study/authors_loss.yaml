# Study: the authors' loss (masked L1 on velocities) instead of the wsade-weighted distance.
run:
  name: study_authors_loss
model:
  loss: velocity_l1
