# Study (re-decide on folds, docs/accuracy.md): the decoder without the paper's residual
# (each step's output is the position change itself, not added to the last input); the
# ablation's B5 -> B6 was better on test with it and worse on validation (+0.049).
run:
  name: study_no_decoder_residual
model:
  net:
    init_args:
      decoder_residual: false
