# Study (issue 36, docs/accuracy.md): two Transformer layers over each scene's agents
# (configs/study/agent_attention_2.yaml) trained over 70 epochs (configs/study/epochs_70.yaml)
# as one member; the two overlays composed, in one file so that `make submit` can name it.
run:
  name: study_agent_attention_2_epochs_70
model:
  net:
    init_args:
      attention_layers: 2
      attention_heads: 4
trainer:
  max_epochs: 70
