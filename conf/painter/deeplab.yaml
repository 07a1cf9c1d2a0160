# The Painter (paper §3.5, PointPainting): the 2D-only DeepLabV3+ on RGB-D, trained on the generated 2D GT.
# Its probabilities paint the points (mtc-paint). Backbone: painter/backbone=resnet18 | resnet50 | resnet101.
defaults:
  - backbone: resnet18
  - _self_
_target_: mtc.models.painter.Painter
network:
  _target_: mtc.models.deeplab.DeepLabV3Plus
  num_classes: 11            # background + the 10 classes
  channels: 128              # ASPP / decoder width: Table 2's "128-dim features"
  low_level_channels: 48
  aux_channels: 256
  dropout: 0.1               # before both classifiers (supplement)
loss:
  _target_: mtc.models.segmenter.SegmentationLoss
  aux_weight: 0.4            # Eq. 3
output_head: dl3             # the probabilities written for painting: dl3 | aux | dl3+aux
ckpt: null                   # start from the painter of an mtc checkpoint (e.g. a trained `cascade=2d` run)
cross_fit_folds: null        # K >= 2: paint each training scene with a Painter trained without it (K more
                             # Painters; mtc.engine.pointpainting). null: the paper's, one Painter paints all
