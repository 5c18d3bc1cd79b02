# Study (issue 36's lever "interaction in the decoder", docs/accuracy.md): one Transformer
# layer over each scene's agents on the encoder's final states (both GRU layers' side by
# side, 240 wide, 4 heads), before the decoder starts from them, with the same learned
# bias from where the agents were last seen as the default's attention layer.
run:
  name: study_decoder_attention
model:
  net:
    init_args:
      decoder_attention_layers: 1
