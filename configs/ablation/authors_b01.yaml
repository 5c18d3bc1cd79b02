# Ablation row B01 as the authors' code had it: GRIP built as their commit of 2019-05-15 (whose message is the paper's 7.2352) built it, quirks included (AuthorsGRIP).
# Paper WSADE (leaderboard): 7.2352.
# Overlay on the base config, composed like the other rows:
#   grip fit --config configs/apolloscape_grip_pp.yaml --config configs/ablation/paper.yaml \
#     --config configs/ablation/authors_b01.yaml
# Not named b01_*.yaml on purpose: grip ablation takes every b*.yaml here as a row and
# composes it on the base, and refuses an overlay that switches the net's class_path (this
# one does: GripPP -> AuthorsGRIP), so such a file would stop the whole table. LightningCLI
# itself composes it (it drops the base's GripPP arguments that AuthorsGRIP lacks).
# The authors' schedule, 500 epochs of which they submitted epoch 197's checkpoint, is far
# beyond this CPU: a scene costs about 3.5 GMAC forward (66.5 M parameters), hours an epoch
# on 2 cores. The epochs here are the base's / paper.yaml's; docs/ablation.md has the row.
run:
  name: ablation_b01_authors
  loggers: [csv]
  wandb_group: ablation
model:
  net:
    class_path: grip_lightning.models.AuthorsGRIP
    init_args:
      position_scale: 150.0   # x / 150, y / 150 (their rescale)
      dropout: 0.5            # on the decoder's output, before its Linear
  loss: position_mse          # their MSE of (x, y) / 150 over the masked future points
  lr: 0.001                   # Adam, no schedule
  lr_schedule: none
data:
  batch_size: 64
  d_close: 10.0               # neighbours closer than 10 m at the last observed frame
  hops: 1                     # max_hop 1: hop 0 = self, hop 1 = neighbours
  graph_norm: authors         # the combined adjacency over its column degrees, split per hop
  max_agents: 120             # their 120 agent slots (AuthorsGRIP's max_agents, linked)
  rotate_p: 0.0               # no augmentation (as row B01)
