# One folder per run (or per multirun job), under paths.log_dir.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
# mtc-train --help: Hydra's group listing, with the entries that are not choices said as such.
help:
  app_name: mtc-train
  header: |
    mtc-train: train (and evaluate) an MTC-RCNN cascade. One option per group, any key overridden:
      mtc-train cascade=3d3d proposer=votenet_small trainer.max_steps=5
      mtc-train -m experiment=synthetic_table1          (a sweep; then mtc-report <sweep folder>)
    README.md and conf/ describe every group.
  footer: |
    Not choices of their groups: data_schema, synthetic_data_schema and trainer_schema are the typed
    schemas the options build on; backbone/ holds the ResNets that painter/backbone and
    seg3dto2d/backbone pick from; experiment/base and experiment/rows are pieces of the experiment
    presets. Hydra's own flags: --hydra-help.
