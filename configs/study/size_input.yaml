# Study (issue 36's lever "shape as input", docs/accuracy.md): each agent's length and
# width from the raw data (ApolloScape's object_length / object_width, at its latest
# observed step), log(1 + metres), as two more input channels on every observed step.
# S2TNet feeds each agent's category, shape and heading; the default has the category.
# In the default since 2026-12-25 (with dropout 0.3): on it this overlay changes nothing.
run:
  name: study_size_input
model:
  net:
    init_args:
      size_input: true
