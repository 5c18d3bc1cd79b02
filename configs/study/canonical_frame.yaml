# Study (beyond the paper and the authors): each scene turned to its axis of motion before
# the net and the forecast turned back, so the net sees every scene in one of two
# orientations and is rotation-equivariant by construction (docs/accuracy.md).
run:
  name: study_canonical_frame
model:
  net:
    init_args:
      canonical_frame: true
