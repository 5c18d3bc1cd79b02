# Study: today's default (configs/apolloscape_grip_pp.yaml), under the study's run name.
run:
  name: study_default
