# Multi-GPU / multi-node training with Lightning's DistributedDataParallel: one process per device.
#   mtc-train trainer=ddp trainer.devices=4                       # 4 GPUs of one machine
#   mtc-train trainer=ddp trainer.accelerator=cpu trainer.devices=2 trainer.sync_batchnorm=false  # 2 CPU processes (gloo)
# Multi-node: run the same command on every node, with trainer.num_nodes=N and the rendezvous in the
# environment: MASTER_ADDR (node 0's address), MASTER_PORT, NODE_RANK (0..N-1), WORLD_SIZE (N x devices);
# under SLURM (srun, or hydra/launcher=slurm, which asks for trainer.num_nodes nodes and trainer.devices
# GPUs and tasks per node) Lightning reads these from SLURM's variables itself. Lightning launches the
# other local processes by re-running the command.
#
# data.batch_size is per process: the paper's batch of 8 on 4 GPUs is data.batch_size=2. Each process
# trains on its own shard (EpochSampler shards itself); validation shards without padding, and the
# metrics gather every rank's scenes, so the per-epoch figures are a single process's (tied scores
# rank by scene id, whatever the ranks' order); the final evaluation runs on rank 0 alone. Each rank
# draws from a random stream of its own (mtc.engine.resume.RNGState), kept per rank in checkpoints. Every
# process needs a validation batch: mtc-train says so before the fit when data.eval_batch_size is too
# large. A painted cascade's cache is painted by rank 0; the others wait for it.
defaults:
  - default
  - _self_

accelerator: gpu
devices: 2
num_nodes: 1
strategy: ddp
# The 2D networks' batch norm sees a few images per GPU: synchronise its statistics over the ranks
# (GPU only; torch's SyncBatchNorm has no CPU kernel, so a CPU run sets it false).
sync_batchnorm: true
