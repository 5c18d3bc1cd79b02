# Study (issue 36's lever "the frame's sign", docs/accuracy.md): the canonical frame turned to
# each scene's main direction of motion, not its axis, so the frame is unique (modulo 360
# degrees) and the net sees every scene one way; one eval pass then suffices, half the cost
# of the default's average over the scene and its half turn.
run:
  name: study_frame_sign
model:
  net:
    init_args:
      canonical_frame: true
      frame_sign: true
      eval_rotations: 1
