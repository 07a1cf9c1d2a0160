# Seg3Dto2D (paper §3.3): the second 2D network, DeepLabV3+ on RGB-D + the 3D-to-2D fusion map of the
# proposals (Eq. 1), 23 input channels. Backbone: seg3dto2d/backbone=resnet18 | resnet50 | resnet101.
defaults:
  - backbone: resnet18
  - _self_
_target_: mtc.models.seg3dto2d.Seg3Dto2D
network:
  _target_: mtc.models.deeplab.DeepLabV3Plus
  num_classes: 11
  channels: 128
  low_level_channels: 48
  aux_channels: 256
  dropout: 0.1
loss:
  _target_: mtc.models.segmenter.SegmentationLoss
  aux_weight: 0.4
  weight: 1.0                # of Eq. 3 in the summed loss (Eq. 7); 0: no 2D supervision (Table 2 row 2)
fusion:
  _target_: mtc.models.fusion.ProposalFusion
  points_per_proposal: 512   # n of Eq. 1
  # n in evaluation; null: points_per_proposal. The paper trains with 512 and evaluates Tables 1, 5, 6, 8
  # with 2048 (Table 4's row; conf/experiment/base/inference_2048.yaml), as refiner.eval_points_per_roi.
  eval_points_per_proposal: null
  # Which points are drawn (the paper's text reads both ways; mtc.models.fusion, rule 2):
  # assigned -- n per proposal among the points assigned to it (each point to the highest-confidence
  # proposal containing it), at most n per proposal in the map; contained -- each proposal draws n of
  # all the points it contains, and every drawn point carries its assigned proposal's features
  # (overlapping proposals paint an object more densely).
  sampling: assigned
  mode: fuse                 # fuse | zeros (Table 5 "without 3D-to-2D fusion": RGB-D only, same network)
                             # | drop (RGB-D only, 4 input channels)
  gradient: true             # the stage's loss trains the Proposer through the map (end to end, Eq. 7);
                             # false: the proposals are detached (a diagnostic, as refiner.fusion_gradient)
num_object_classes: 10
eval_sampling_seed: 0        # seeds the fusion's point draws of every evaluation forward pass (a stream apart from the Refiner's)
output_head: dl3             # the probabilities handed on when the caller does not choose: dl3 | aux | dl3+aux
ckpt: null
