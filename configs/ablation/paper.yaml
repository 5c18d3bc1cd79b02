# The paper's rows, not today's defaults: the settings in which the base config goes beyond
# the paper, put back for every row. grip ablation composes it between the base and each
# row's overlay: --config configs/apolloscape_grip_pp.yaml --config THIS --config ROW.
trainer:
  max_epochs: 45              # the paper's schedule length (grip ablation passes its own)
model:
  net:
    init_args:
      eval_rotations: 1   # no eval-time rotation averaging (the paper has none)
      trainable_graph: true   # the paper's G_fixed + G_train (B7 onwards)
      r: 30                   # the paper's B12 / B13 (B9-B11 set theirs)
      canonical_frame: false  # scenes as they come (the paper's)
      agent_types: 0          # no agent-type input (the paper's)
data:
  batch_size: 64              # the paper's (the schedule's epochs are grip ablation's)
