# Every run also gets mtc.engine.resume's RNGState and DataPosition (added by build_trainer), so
# `mtc-train ... ckpt_path=last` after a kill resumes exactly where the last checkpoint stopped.
model_checkpoint:
  # One checkpoint per epoch (the newest kept) and last.ckpt with it, written when the epoch's
  # training ends (after its validation, if it validates): Lightning resumes such a checkpoint at
  # the next epoch, which may change data.batch_size or the GPU count (not under trainer.max_steps,
  # which Lightning resumes an epoch short: refused, mtc.engine.resume). Lightning's default wrote it
  # when a validation ended instead wherever trainer.check_val_every_n_epoch != 1, and resumed it
  # inside the epoch it ended. The step checkpoint below bounds what a kill loses.
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch{epoch:03d}"
  auto_insert_metric_name: false
  save_last: true
  save_top_k: 1
  every_n_epochs: 1
  save_on_train_epoch_end: true
  # Both checkpoint callbacks write last.ckpt; without this the second would write last-v1.ckpt.
  enable_version_counter: false
step_checkpoint:
  # last.ckpt every N optimizer steps too, mid-epoch, so that a killed run loses at most N steps:
  # callbacks.step_checkpoint.every_n_train_steps=N (0: off, epoch ends only). It writes the same
  # last.ckpt as model_checkpoint (save_top_k: 0 keeps no other file); ckpt_path=last takes the newest.
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  save_last: true
  save_top_k: 0
  every_n_train_steps: 200
  enable_version_counter: false
learning_rate_monitor:
  _target_: pytorch_lightning.callbacks.LearningRateMonitor
  logging_interval: epoch
progress_bar:
  # Dropped when trainer.enable_progress_bar=false. Outside a terminal (CI logs) rich draws no live
  # bar: it prints the finished bars once, when each loop ends.
  _target_: pytorch_lightning.callbacks.RichProgressBar
