# VoteNet in its SUN RGB-D configuration (paper §3.2): the Proposer stage.
_target_: mtc.models.proposer.Proposer
network:
  _target_: mtc.models.votenet.VoteNet
  # The point MLPs' first weights: pytorch (PyTorch's default) | kaiming (VoteNet's SharedMLP init,
  # Kaiming-normal, 2.45x larger). One main-job run each (2026-12-24): 15.0 / 1.7 / 3.4 against
  # 13.9 / 1.6 / 3.3 AP@0.25 / AP@0.50 / mAP, within the evaluation seeds' spread (docs/results.md).
  conv_init: pytorch
  backbone:
    _target_: mtc.models.pointnet2.PointNet2Backbone
    input_feature_dim: null       # null: 1 (height) + the data's painted channels (data.painter_channels)
    num_points: [2048, 1024, 512, 256]
    radii: [0.2, 0.4, 0.8, 1.2]
    num_neighbours: [64, 32, 16, 16]
    sa_mlps: [[64, 64, 128], [128, 128, 256], [128, 128, 256], [128, 128, 256]]
    fp_mlps: [[256, 256], [256, 256]]
    # furthest point sampling: auto (numba on CPU, torch on GPU) | torch | numba | cuda_graph (GPU only:
    # the torch path replayed as CUDA graphs, fewer launches, the same centres)
    fps_backend: auto
  voting:
    _target_: mtc.models.votenet.VotingModule
    seed_feature_dim: 256
    vote_factor: 1
  proposal_head:
    _target_: mtc.models.votenet.ProposalHead
    num_proposals: 256
    radius: 0.3
    num_neighbours: 16
    seed_feature_dim: 256
    fps_backend: ${..backbone.fps_backend}
    # Cluster centres, in training / in evaluation (validation too): vote_fps (FPS over the votes) |
    # seed_fps (FPS over the seeds, their votes). VoteNet's protocol: it trains with vote_fps and
    # evaluates SUN RGB-D with seed_fps (its README's eval command), as MMDetection3D's VoteNet does
    # (sample_mod vote / seed); the paper does not say. The weights do not depend on the evaluation's
    # choice. A checkpoint written before this key existed evaluates with vote_fps, as it was evaluated
    # then (the constructor's default); +proposer.network.proposal_head.eval_cluster_sampling=seed_fps
    # on mtc-eval gives it this protocol.
    cluster_sampling: vote_fps
    eval_cluster_sampling: seed_fps
loss:
  _target_: mtc.models.votenet_loss.VoteNetLoss
  near_threshold: 0.3
  far_threshold: 0.6
postprocess:
  _target_: mtc.models.postprocess.ProposalPostprocess
  nms_iou: 0.25
  nms_mode: axis_aligned
  per_class_nms: true
  per_class_proposal: true
  score_threshold: 0.05
  min_points_in_box: 5            # a box holding fewer input points is dropped (VoteNet; MMDetection3D: 6)
fusion_dropout: 0.5              # painted points only: the paint of half of each training batch's scenes is zeroed
ckpt: null                      # start from the proposer of an mtc checkpoint (e.g. a trained `cascade=3d` run)
