# @package _global_
# The full MTC-RCNN (Table 1, "Ours (2D->3D->2D->3D)"): points painted with the Painter's predictions
# (PointPainting, §3.5) -> proposals -> Seg3Dto2D -> the Refiner fused with its predictions. Without
# a painter cache (data.painter_cache_dir) mtc-train trains the Painter first (or takes painter.ckpt=PATH),
# paints the train and val splits, then trains this cascade on the painted points.
cascade:
  name: 2d3d2d3d
  stages: [proposer, seg3dto2d, refiner]
  painter: true           # the points carry the Painter's class probabilities
  recursions: 1           # passes at evaluation (§3.5; 2d3d_x3 = 2, (2D->3D) x 3); training runs one
  repaint_from: seg3dto2d # the 2D stage whose predictions repaint the points of the next pass
  repaint_head: dl3+aux   # ... which of its heads: dl3 | aux | dl3+aux
refiner:
  segmentation_stage: seg3dto2d
