# Study (issue: reproduce GRIP++'s margin): the authors' block on today's default.
# graph op -> BN -> ReLU -> temporal conv (kernel 5) -> BN -> + residual -> ReLU.
# grip fit --config configs/apolloscape_grip_pp.yaml --config configs/study/authors_block.yaml
run:
  name: study_authors_block
model:
  net:
    init_args:
      relu_after_graph: true
      temporal_kernel: 5
