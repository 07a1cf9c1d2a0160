# @package _global_
# The main job's budget (`make train`, the default): the full cascade trained from scratch in about 20
# minutes on a 2-core laptop CPU -- the paper's recipe shape (AdamW, x0.1 at 2/3 and 7/8 of training)
# over 12 epochs of the 200 synthetic rooms. The Painter, trained first as a run of its own, gets the
# same 12 epochs (painter_run: {trainer: {max_epochs: N}} to change that). On an idle 2-core CPU:
# synthesis + Painter 6 min 22 s, the cascade ~55 s an epoch -- about 18 minutes in all (22 min 44 s
# with two other jobs on the cores). A demonstration of the whole path, not
# a converged model: recipe=synthetic_small trains 40 epochs, the paper 240.
defaults:
  - synthetic_small
  - _self_
recipe:
  name: laptop
  scheduler:
    milestones: [6, 8]
trainer:
  max_epochs: 9
  check_val_every_n_epoch: 3
