# @package _global_
# VoteNet alone: the paper's 3D-only, one-stage baseline (Table 3). The stages run in this order,
# each from the config group of the same name. (A cascade file is global so that it can set how its
# stages connect, e.g. which 2D stage the refiner fuses; it comes after the stage groups.)
cascade:
  name: 3d
  stages: [proposer]
