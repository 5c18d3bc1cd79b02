# Study (docs/accuracy.md): Adam at lr 0.002, the paper's 0.001 (screened on fold 0 at r = 30
# with the trainable graph on 2026-12-20, worse; rerun on today's default).
run:
  name: study_lr_002
model:
  lr: 0.002
