# Real SUN RGB-D v2 (the sunrgbd_trainval layout of the standard MATLAB extraction), the paper's settings.
defaults:
  - data_schema
  - _self_

_target_: mtc.data.datamodule.SUNRGBDDataModule
root: ${paths.data_dir}/sunrgbd/sunrgbd_trainval
label_version: v2
num_points: 20000
# Training batch: >= 2 where a 2D network trains (BatchNorm). A last batch of one scene is dropped
# (5,285 scenes leave one at batch 2 and 4); data.drop_last=true drops any smaller last batch.
batch_size: 8
num_workers: 4
augmentation:
  short_side_range: [480, 600]
eval_short_side: null
sampling_seed: 0
painter_cache_dir: null
painter_channels: null
painter_source: null          # meta.json's source of the cache the run trained on (set by mtc-train)
held_out_fold: null            # {index: k, folds: K}: train without fold k of K (cross-fitted painting)
pin_memory: true
persistent_workers: true
