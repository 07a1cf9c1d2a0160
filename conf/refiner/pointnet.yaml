# The Refiner (paper §3.4, losses Eq. 4-6): LiDAR-RCNN-style refinement of the Proposer's boxes by a
# PointNet on the points of each enlarged proposal, optionally fused with a 2D stage's predictions.
# 3D only by default; 3D->2D->3D sets segmentation_stage=seg3dto2d (conf/cascade/3d2d3d.yaml).
_target_: mtc.models.refiner.Refiner
network:
  _target_: mtc.models.refiner_network.RefinerPointNet
  in_channels: null             # null: 9 geometric features + the fused channels (11 probabilities / 128 DL3 features)
  num_classes: 10               # C object classes; the class head predicts C + 1 (background last)
  point_mlp: [128, 128, 1024]   # shared point MLP (1x1 conv + BatchNorm; no ReLU before the max pool)
  fc: [512, 512]                # shared fully connected layers after the max pool
  head_channels: 512            # the hidden layer of each head (box residuals, class, IoU)
  dropout: 0.1                  # before each head's output layer (supplement)
  input_norm: true              # BatchNorm of the raw per-point features (LiDAR-RCNN's pre_bn): true | geometric (the 9 geometric only) | false
postprocess:                    # NMS + per-class expansion of the refined boxes, as the Proposer's
  _target_: mtc.models.postprocess.ProposalPostprocess
  nms_iou: 0.25
  nms_mode: axis_aligned
  per_class_nms: true
  per_class_proposal: true
  score_threshold: 0.05         # on refined_confidence (see score_mode)
  min_points_in_box: 5            # a box holding fewer input points is dropped (VoteNet; MMDetection3D: 6)
points_per_roi: 512             # points drawn per proposal in training (with replacement when fewer)
eval_points_per_roi: 512        # ... in evaluation (Table 4: 512 | 1024 | 2048 | 4096)
enlarge_ratio: 1.2              # RoI sizes = proposal sizes x ratio + 2 x margin
enlarge_margin: 0.0             # metres added on each side (LiDAR-RCNN enlarges by a margin)
positive_iou: 0.25              # 3D IoU with the matched GT from which a proposal gets class and box targets
segmentation_stage: null        # 2D-to-3D fusion: null (3D only) | seg3dto2d | painter
fusion_train: aux               # fused in training: aux | dl3 | dl3_features (Table 2)
fusion_test: dl3+aux            # fused in evaluation: aux | dl3 | dl3+aux | dl3_features (with dl3_features in training);
                                # diagnostics: zeros (no 2D input, as a fusion-dropped scene) | gt (the one-hot GT segmentation)
fusion_dropout: 0.5             # share of each training batch's scenes fused with zeros (sample-level dropout)
fusion_gradient: true           # the Refiner's loss trains the 2D stage through what it fuses (end to end); false: detached
num_seg_classes: 11             # channels of the fused probabilities (background + 10 classes)
dl3_feature_channels: 128       # channels of the fused DL3 features
score_mode: objectness_iou      # detection score: objectness_iou (Proposer objectness x IoU estimate) | class_iou (P(fg) x IoU) | class | iou
class_source: refiner           # the refined boxes' class: refiner (its class head: the paper's, §3.4) | proposer (the
                                # Proposer's) | product (both, normalised: pointnet_small's, measured best on the
                                # synthetic rooms, docs/results.md; not measured on SUN RGB-D)
box_weight: 1.0                 # Eq. 4: box_weight L_box + cls_weight L_cls + iou_weight L_iou
cls_weight: 1.0
iou_weight: 1.0
smooth_l1_beta: 1.0             # Eq. 5's smooth-L1 transition point
eval_sampling_seed: 0           # seeds the point draws of every evaluation forward pass (a stream apart from the fusion's)
eval_chunk_points: 262144       # evaluation runs the PointNet over chunks of at most this many RoI points (RoIs x points per RoI): bounds its memory
ckpt: null                      # start from the refiner of an mtc checkpoint
