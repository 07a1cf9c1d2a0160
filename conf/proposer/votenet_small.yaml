# VoteNet shrunk for CPU training on the synthetic data (4k points): a quarter of the points at every
# level, half the channels, 64 proposals (synthetic rooms hold at most 8 objects). Same architecture
# and losses; ~0.5 s per training step of 8 scenes on a 2-core CPU.
defaults:
  - votenet
  - _self_
network:
  backbone:
    num_points: [512, 256, 128, 64]
    num_neighbours: [16, 16, 16, 8]
    sa_mlps: [[32, 32, 64], [64, 64, 128], [64, 64, 128], [64, 64, 128]]
    fp_mlps: [[128, 128], [128, 128]]
  voting:
    seed_feature_dim: 128
  proposal_head:
    num_proposals: 64
    seed_feature_dim: 128
