# Procedural SUN RGB-D-like rooms (mtc-data synth), generated on first use into paths.data_dir.
# Small: 240x320 images, 4k points -- a laptop CPU trains on it in minutes.
defaults:
  - synthetic_data_schema
  - _self_

_target_: mtc.data.synthetic_datamodule.SyntheticDataModule
root: ${paths.data_dir}/synthetic/sunrgbd_trainval
synthesize:
  train: 200
  val: 50
  seed: 0
  height: 240
  width: 320
label_version: v2
num_points: 4096
batch_size: 8
num_workers: 2
augmentation:
  short_side_range: [216, 264]   # the paper's [480, 600] scaled to 240-pixel images
eval_short_side: null            # evaluate at the native size
sampling_seed: 0
painter_cache_dir: null
painter_channels: null
painter_source: null          # meta.json's source of the cache the run trained on (set by mtc-train)
held_out_fold: null            # {index: k, folds: K}: train without fold k of K (cross-fitted painting)
pin_memory: false
persistent_workers: false
