# VoteNet alone: the paper's 3D-only, one-stage baseline (Table 3). The stages run in this order,
# each from the config group of the same name.
name: 3d
stages: [proposer]
