# Real SUN RGB-D v2 (the sunrgbd_trainval layout of the standard MATLAB extraction), the paper's settings.
defaults:
  - data_schema
  - _self_

_target_: mtc.data.datamodule.SUNRGBDDataModule
root: ${paths.data_dir}/sunrgbd/sunrgbd_trainval
label_version: v2
num_points: 20000
batch_size: 8
num_workers: 4
augmentation:
  short_side_range: [480, 600]
eval_short_side: null
sampling_seed: 0
painter_cache_dir: null
painter_channels: null
held_out_fold: null            # {index: k, folds: K}: train without fold k of K (cross-fitted painting)
pin_memory: true
persistent_workers: true
