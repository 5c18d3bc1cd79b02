# Study (beyond the paper and the authors): the scene-frame positions (metres / 10) as two
# more input channels beside the velocities, so the graph op's neighbour sums carry where
# the neighbours are, not only how they move (docs/accuracy.md).
run:
  name: study_position_input
model:
  net:
    init_args:
      position_input: true
      position_scale: 10.0
