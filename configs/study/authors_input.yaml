# Study: the authors' input BatchNorm on today's default (their heading channel is not
# implemented yet).
run:
  name: study_authors_input
model:
  net:
    init_args:
      input_batchnorm: true
