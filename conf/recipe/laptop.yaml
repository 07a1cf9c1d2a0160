# @package _global_
# The main job's budget (`make train`, the default): the full cascade trained from scratch on a 2-core
# laptop CPU -- the paper's optimiser (AdamW) over 9 epochs of the 200 synthetic rooms, with one x0.1
# step before the last epoch. The Painter, trained first as a run of its own, gets the same 9 epochs
# (painter_run: {trainer: {max_epochs: N}} to change that). 9 epochs rather than 12 because 12 took
# 18-25 min on the 2-core AMD EPYC VMs of 2026-12-13/21 (over the 20 we aim for); 9 take ~3/4 of that:
# 13 min 14 s from a fresh clone on 2026-12-22's Zen 3 VM, 31-42 min on that day's Zen 1 VM (whose
# cascade step is 3x slower), with the same figures on both.
# One late step rather than the paper's two (at 2/3 and 7/8 of training, [6, 8] here): this short a
# training is still on the steep part of its curve at epoch 6. Measured 2026-12-22 (docs/results.md;
# evaluated with vote_fps, as before 2026-12-24), once trainings repeat bit for bit, with one Painter:
# AP@0.25 11.0 ([8]) against 6.6 ([6, 8]) at
# seed 0, 15.7 against 10.9 at seed 1 (both schedules identical up to epoch 5, then +10.1 / +13.0
# points of validation AP@0.25 at the full rate against +5.6 / +7.0); before that fix, [6, 8]
# 5.4-10.0 and [8] 10.2-16.6 in six runs. The same time; the Painter 14.1 against 14.0.
# A tour of the whole path, not a converged model: recipe=synthetic_small trains 40 epochs, the
# paper 240.
defaults:
  - synthetic_small
  - _self_
recipe:
  name: laptop
  scheduler:
    milestones: [8]
trainer:
  max_epochs: 9
  check_val_every_n_epoch: 3
