# Study (issue 36, docs/accuracy.md): the decoder in each agent's own frame. The decoder's
# velocities are turned to the agent's direction of travel over its history (the scene's
# frame for one that moved less than 1 m), the forecast turned back; the encoder and the
# interaction layers keep the scene's (canonical) frame.
run:
  name: study_agent_frame_decoder
model:
  net:
    init_args:
      agent_frame: decoder
