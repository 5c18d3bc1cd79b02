# Study (issue 36's lever "attention over agents", docs/accuracy.md): one Transformer layer
# over each scene's agents after the graph-conv blocks, at every observed step, with a
# learned per-head bias from where each agent was last seen relative to the other
# (models/agent_attention.py): the graph op sums neighbours within d_close with fixed
# weights; attention weighs every agent of the scene. S2TNet's idea, beside the graph op.
run:
  name: study_agent_attention
model:
  net:
    init_args:
      attention_layers: 1
      attention_heads: 4
