# @package _global_
# The Proposer and Seg3Dto2D, trained jointly (the 2D loss reaches the Proposer through the fusion map):
# the first half of 3D->2D->3D, for studying the 3D-to-2D fusion (Table 5). Start the Proposer from a
# trained 3D run with proposer.ckpt=PATH.
cascade:
  name: 3d2d
  stages: [proposer, seg3dto2d]
