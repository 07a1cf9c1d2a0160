# @package _global_
# The default protocol: one training, evaluated with 3 point-sampling seeds (mean ± std over them).
# A multirun sweeps only the rows of its preset (and whatever the command line adds, e.g. seed=0,1).
eval:
  seeds: [0, 1, 2]
