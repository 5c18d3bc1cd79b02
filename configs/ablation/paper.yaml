# The paper's rows, not today's defaults: every setting in which the base config goes beyond
# the paper (Li, Ying, Chuah: GRIP++, Sec. IV), put back for every row, so row B13 is the
# paper's recipe and the steps the project adds on top (docs/accuracy.md) are measured apart.
# grip ablation composes it between the base and each row's overlay:
#   --config configs/apolloscape_grip_pp.yaml --config THIS --config ROW.
trainer:
  # the paper gives no epoch count; grip ablation's schedule (short 7 / full 45) replaces it
  max_epochs: 45
  gradient_clip_val: null     # the paper clips nothing (Adam, its defaults)
model:
  net:
    init_args:
      eval_rotations: 1       # no eval-time rotation averaging (the paper has none)
      trainable_graph: true   # the paper's G_fixed + G_train (B7 onwards)
      r: 30                   # the paper's B12 / B13 (B9-B11 set theirs)
      num_seq2seq: 3          # the paper's 3 Seq2Seq nets (B8 onwards; B1-B7 set 1)
      canonical_frame: false  # scenes as they come (the paper's)
      agent_types: 0          # no agent-type input (the paper's)
      attention_layers: 0     # no attention over agents (the paper has the graph op only)
      size_input: false       # no agent size input (the paper's)
      dropout: 0.5            # the paper's, after each graph op
  loss: distance              # the paper's (1/t_f) sum ||Y_pred - Y_gt||, masked
  lr_schedule: none           # Adam at its defaults, no schedule (the paper's)
data:
  batch_size: 64              # the paper's
