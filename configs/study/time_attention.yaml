# Study (issue 36's lever "attention over time", docs/accuracy.md): on the default (one
# attention layer over the agents), one Transformer layer over each agent's observed steps
# after it, with a learned per-head bias from the time offset (models/time_attention.py):
# the blocks' temporal convs see temporal_kernel neighbouring steps; attention lets every
# step read every observed step. S2TNet's temporal Transformer, beside the convs.
run:
  name: study_time_attention
model:
  net:
    init_args:
      time_attention_layers: 1
