# Study: the trainable graph starting at ones (the authors') instead of zeros.
run:
  name: study_authors_graph_init
model:
  net:
    init_args:
      graph_init: ones
