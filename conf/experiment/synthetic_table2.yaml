# @package _global_
# Table 2: head-fusion policies (refiner.fusion_train x fusion_test). Four trainings, one per
# training fusion (none = 3d3d, dl3_features, dl3, aux); each job's base evaluation is its first
# test fusion and the variant dl3+aux the second, on the same weights - rows/table2/.
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table2   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/synthetic
  - _self_
eval:
  train_split: true   # Table 2's train column: the training scenes evaluated (evaluation/train_split/)
table:
  name: table2
hydra:
  sweeper:
    params:
      +experiment/rows/table2@_global_: none,dl3_features,dl3,aux
