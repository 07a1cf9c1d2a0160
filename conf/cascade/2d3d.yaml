# @package _global_
# PointPainting + VoteNet (§3.5's first step alone): the Proposer on points painted with the Painter's
# class probabilities, no refinement. Not a row of the paper's tables; the paint-quality ablation of
# docs/results.md (which paint the Proposer is given: none = 3d, the Painter's, cross-fitted Painters'
# (painter.cross_fit_folds), the ground truth's: scripts/paint_ground_truth.py). Trained as 2d3d2d3d:
# the Painter first (or painter.ckpt / data.painter_cache_dir), then the Proposer on the painted points.
cascade:
  name: 2d3d
  stages: [proposer]
  painter: true
