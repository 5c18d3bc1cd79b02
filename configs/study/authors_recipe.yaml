# The authors' public code's model and loss (issue items 2-7 at once): ReLU after the graph op
# and temporal kernel 5, dropout on the decoder output only, an input BatchNorm, the heading
# channel, G_train from ones, 2 hops with their column-degree normalisation, masked L1 on
# velocities. Their schedule (split points, constant lr) is configs/study/split_points.yaml.
run:
  name: study_authors_recipe
model:
  loss: velocity_l1
  net:
    init_args:
      relu_after_graph: true
      temporal_kernel: 5
      dropout_at: decoder
      input_batchnorm: true
      heading_input: true
      graph_init: ones
data:
  hops: 2
  graph_norm: authors
