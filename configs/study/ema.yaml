# Study (beyond the paper and the authors): validate, checkpoint and test an exponential
# moving average of the weights (decay 0.995 per step: about the last 200 steps, 3-5 epochs).
run:
  name: study_ema
model:
  ema_decay: 0.995
