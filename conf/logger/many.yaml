# CSV, TensorBoard and wandb (offline) together: each logger's own file, composed here.
defaults:
  - csv
  - tensorboard
  - wandb
