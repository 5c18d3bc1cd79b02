# The paper's rows, not today's defaults: the settings in which the base config goes beyond
# the paper, put back for every row. grip ablation composes it between the base and each
# row's overlay: --config configs/apolloscape_grip_pp.yaml --config THIS --config ROW.
model:
  net:
    init_args:
      eval_rotations: 1   # no eval-time rotation averaging (the paper has none)
      trainable_graph: true   # the paper's G_fixed + G_train (B7 onwards)
