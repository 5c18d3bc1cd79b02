# Study (beyond the paper and the authors): a one-hot of the agent type (ApolloScape's five)
# as input channels, so the net can tell a parked car from a standing pedestrian.
run:
  name: study_agent_type
model:
  net:
    init_args:
      agent_types: 5
