# Study (issues of speed and accuracy, docs/accuracy.md): one Seq2Seq net instead of the
# paper's ensemble of 3 (B7 -> B8) and the 45-epoch schedule in its place: the 3 nets' GRU
# products are about 2/3 of the default's training step, so one net trains 45 epochs in
# about the time 3 train 28. Does the longer schedule buy back the ensemble?
run:
  name: study_one_seq2seq_45
trainer:
  max_epochs: 45
model:
  net:
    init_args:
      num_seq2seq: 1
