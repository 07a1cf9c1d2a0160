# @package _global_
# Table 3: VoteNet's short and long schedule vs the two-stage 3d3d - rows/table3_synthetic/.
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table3   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/synthetic
  - _self_
table:
  name: table3
hydra:
  sweeper:
    params:
      +experiment/rows/table3_synthetic@_global_: votenet_180ep,votenet_240ep,3d3d_240ep
