# Study (issue 36, docs/accuracy.md): two Transformer layers over each scene's agents after
# the graph-conv blocks instead of one (configs/study/agent_attention.yaml).
run:
  name: study_agent_attention_2
model:
  net:
    init_args:
      attention_layers: 2
      attention_heads: 4
