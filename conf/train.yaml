# mtc-train: compose one run from one choice per concern. Every group is a folder of conf/.
#   mtc-train cascade=3d proposer=votenet_small trainer.max_steps=5
#   mtc-train cascade=2d painter/backbone=resnet50
#   mtc-train experiment=sunrgbd_paper_3d data.root=/data/sunrgbd_trainval
# Every stage group is composed; the cascade builds the stages it lists (cascade.stages) and, coming
# after them, sets how they connect.
# recipe comes after trainer and data because it sets some of their keys (epochs, clipping, batch).
defaults:
  - train_schema
  - data: synthetic
  - painter: deeplab
  - proposer: votenet_small
  - seg3dto2d: deeplab
  - refiner: pointnet_small
  - cascade: 3d
  - trainer: default
  - logger: csv
  - callbacks: default
  - paths: default
  - hydra: default
  - recipe: synthetic_small
  - experiment: null
  - _self_

task_name: train
seed: 0
# Resume: a checkpoint path, or "last" for the newest last.ckpt of this run's folder.
ckpt_path: null
# Evaluate the final model with the paper's protocol (K point-sampling seeds) after training.
evaluate: true
eval:
  seeds: [0, 1, 2]
  iou_thresholds: null   # null = 0.25:0.95:0.05 (the paper's mAP)
  pictures: 4            # validation scenes drawn with every 2D head next to the GT (evaluation/pictures/)
