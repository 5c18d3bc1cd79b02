# Study (docs/accuracy.md): decoder_attention.yaml with dropout 0.2 on the residual branches
# of both attention layers (over the agents' steps and over their encoder states), in
# training: the attention over the states fits the training recordings better (lower
# training loss) and validates worse, an overfit dropout may take back.
run:
  name: study_decoder_attention_dropout
model:
  net:
    init_args:
      decoder_attention_layers: 1
      attention_dropout: 0.2
