# Multi-GPU data-parallel training (Lightning DDP): one process per GPU, gradients averaged,
# BatchNorm statistics synchronised, validation metrics reduced across ranks (torchmetrics) and
# each rank reading its share of the data (Lightning inserts a DistributedSampler).
#   bevmtl-train trainer=ddp trainer.devices=4
#   bevmtl-train trainer=ddp trainer.devices=8 trainer.num_nodes=2   # on each node (SLURM: see
#                                                                     # hydra/launcher=slurm)
# The effective batch is data.batch_size x devices x num_nodes. Lightning relaunches the
# command once per extra GPU, so do not combine strategy=ddp with a local multirun (-m):
# sweep sequentially with trainer.strategy=ddp_spawn, or submit with hydra/launcher=slurm.
defaults:
  - gpu
  - _self_
devices: -1
num_nodes: 1
strategy: ddp
sync_batchnorm: true
use_distributed_sampler: true
