# @package _global_
# The main job's budget (`make train`, the default): the full cascade trained from scratch on a 2-core
# laptop CPU -- the paper's recipe shape (AdamW, x0.1 at 2/3 and 7/8 of training) over 9 epochs of the
# 200 synthetic rooms. The Painter, trained first as a run of its own, gets the same 9 epochs
# (painter_run: {trainer: {max_epochs: N}} to change that). 9 rather than 12 because 12 took 18-25 min
# on the 2-core AMD EPYC VMs of 2026-12-13/21 (twice over the 20 we aim for); 9 take ~3/4 of that.
# On 2026-12-22's VM, a Zen 1 at 2.0 GHz whose cascade step is 2.6x slower, 9 epochs took 31 min.
# The cut costs the figures: AP@0.25 5.4 in that run, 12-18 in four 12-epoch runs (docs/results.md).
# A tour of the whole path, not a converged model: recipe=synthetic_small trains 40 epochs, the
# paper 240.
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
