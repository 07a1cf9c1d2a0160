# @package _global_
# Table 3: VoteNet's short and long schedule vs the two-stage 3d3d - rows/table3_synthetic/.
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table3            (protocol=paper: x 5 training seeds)
defaults:
  - base/synthetic
  - _self_
table:
  name: table3
hydra:
  sweeper:
    params:
      +experiment/rows/table3_synthetic@_global_: votenet_180ep,votenet_240ep,3d3d_240ep
