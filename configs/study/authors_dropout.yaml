# Study: the authors' dropout place on today's default: none in the blocks, 0.5 on the
# decoder GRU output before its linear head.
run:
  name: study_authors_dropout
model:
  net:
    init_args:
      dropout_at: decoder
