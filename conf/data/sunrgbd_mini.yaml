# The four real scenes beside the checkout (../shared/data/sunrgbd_mini, found from any working
# directory: mtc.engine.resolvers): a real-format smoke test, never a source of results.
defaults:
  - sunrgbd
  - _self_
root: ${mtc_checkout:}/../shared/data/sunrgbd_mini/sunrgbd_trainval
num_points: 8192
batch_size: 2
num_workers: 0
pin_memory: false
persistent_workers: false
