# Multirun jobs as SLURM jobs through hydra-submitit-launcher (one sbatch array, one job per sweep row):
#   mtc-train -m hydra/launcher=slurm experiment=paper_table1 protocol=paper data.root=/data/sunrgbd_trainval
#   mtc-train -m hydra/launcher=slurm hydra.launcher.partition=gpu hydra.launcher.timeout_min=2880 ...
# Every key below is the plugin's (SlurmQueueConf); the rest keep its defaults (qos, account, constraint,
# additional_parameters: {mail-user: ...}, setup: ["module load cuda"], ...). For a local try of the
# same machinery: hydra/launcher=submitit_local (the plugin's own config).
# Multi-GPU jobs: say it once, to Lightning -- `trainer=ddp trainer.devices=4 trainer.num_nodes=2` -- and
# the job asks SLURM for those nodes, GPUs and one task per GPU (Lightning's DDP reads SLURM's variables
# and refuses a job whose tasks per node differ from trainer.devices, but only once it has queued and
# started). Each task sees every GPU of its node: Lightning picks cuda:<local rank>, so GPUs are not
# bound per task. Hydra resolves these keys once, without the sweep's overrides, for the whole sbatch
# array: a sweep whose jobs set other trainer.devices / trainer.num_nodes (the keys, the trainer group,
# a preset) is refused when submitted (mtc.engine.sweep_checks); run one sweep per device count.
defaults:
  - submitit_slurm
  - _self_

partition: null            # sbatch --partition; null: the cluster's default partition
timeout_min: 4320          # minutes per job: 3 days. The issue's GPU target puts a 240-epoch SUN RGB-D
                           # training at ~1 day, but no GPU has measured it yet (docs/sunrgbd.md §5), and a
                           # painted cascade trains its Painter first in the same job. A job killed at the
                           # limit resumes when its sweep is rerun into its folder:
                           #   mtc-train -m ... hydra.sweep.dir=<the sweep> ckpt_path=last
nodes: ${trainer.num_nodes}
gpus_per_node: ${trainer.devices}  # GPUs per node, all visible to every task of the node (a sweep of one-process
                                   # CPU jobs: hydra.launcher.gpus_per_node=0 hydra.launcher.tasks_per_node=1)
tasks_per_node: ${.gpus_per_node}  # one task (process) per GPU, as Lightning's DDP expects under SLURM
cpus_per_task: 8           # data-loading workers (data.num_workers) + the main process
mem_gb: 64                 # per node
max_num_timeout: 0         # resubmissions after hitting timeout_min (0: none)
array_parallelism: 64      # sweep jobs running at the same time
