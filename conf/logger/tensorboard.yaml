# TensorBoard event files under <run>/tensorboard/version_<n>/:  tensorboard --logdir <run>/tensorboard
tensorboard:
  _target_: pytorch_lightning.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}
  name: tensorboard
  default_hp_metric: false   # no placeholder hp_metric scalar: the figures are logged under their own names
