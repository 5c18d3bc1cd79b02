# Study (issue 36, docs/accuracy.md): each agent in its own frame. The encoder's velocity
# channels and the decoder's velocities are turned to the agent's direction of travel over
# its history (the scene's frame for one that moved less than 1 m), with that direction,
# as (cos, sin) in the scene's frame, as two more input channels; the forecast is turned
# back. The interaction layers' relative positions stay in the scene's frame.
run:
  name: study_agent_frame
model:
  net:
    init_args:
      agent_frame: agent
