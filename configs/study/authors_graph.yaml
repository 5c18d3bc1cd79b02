# Study: the authors' graph on today's default: 2 hops, one column-degree normalisation of
# I + A1 + A2 split per hop.
run:
  name: study_authors_graph
data:
  hops: 2
  graph_norm: authors
