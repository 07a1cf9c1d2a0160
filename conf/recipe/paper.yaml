# @package _global_
# The paper's training recipe (supplement): AdamW(0.9, 0.999), lr 5e-4, weight decay 0.01 for 3D and
# 1e-4 for 2D parameters, x0.1 at epochs 160 and 210 of 240, batch 8, gradient-norm clipping at 10.
recipe:
  name: paper
  optimizer:
    _target_: torch.optim.AdamW
    _partial_: true
    lr: 5.0e-4
    betas: [0.9, 0.999]
  # Overridden as a whole, recipe.weight_decay={3d:0.02,2d:1e-4}: Hydra's override grammar takes no
  # dotted key that starts with a digit (recipe.weight_decay.3d=... is a parse error).
  weight_decay:
    3d: 0.01
    2d: 1.0e-4
  scheduler:
    _target_: torch.optim.lr_scheduler.MultiStepLR
    _partial_: true
    milestones: [160, 210]
    gamma: 0.1
  # What trainer.gradient_clip_val's norm is taken over: global (the paper's: all the cascade's
  # gradients together) or stage (each stage's on its own, so the Proposer's large norm does not
  # also scale the later stages' down; docs/results.md).
  gradient_clip_scope: global
trainer:
  max_epochs: 240
  gradient_clip_val: 10
  gradient_clip_algorithm: norm
  # Validation every 10 epochs, as VoteNet's train.py evaluates (the paper does not say): a pass over
  # SUN RGB-D's 5,050 val scenes costs about an epoch of training (8 min at the 10 scenes/s inference
  # target against 5.5 at 16 scenes/s training), so validating every epoch would double the 240
  # epochs' time. 240 and 180 (Table 3) are multiples: the last epoch is validated.
  check_val_every_n_epoch: 10
data:
  batch_size: 8
