# Study (docs/accuracy.md): dropout 0.3 after each graph op, the paper's 0.5 (screened at
# r = 30 with the trainable graph on 2026-12-20, worse: +0.012; rerun on today's default,
# which has an attention layer and one Seq2Seq net).
# In the default since 2026-12-25 (with the size input): on it this overlay changes nothing.
run:
  name: study_dropout_03
model:
  net:
    init_args:
      dropout: 0.3
