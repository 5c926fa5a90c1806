# Data-parallel training on the CPU: 2 processes talking over gloo (Lightning picks gloo for
# CPU devices). For testing distributed code paths on a machine without GPUs.
#   bevmtl-train trainer=ddp_cpu
defaults:
  - cpu
  - _self_
devices: 2
num_nodes: 1
strategy:
  _target_: pytorch_lightning.strategies.DDPStrategy
  process_group_backend: gloo
# SyncBatchNorm needs GPU modules: on the CPU each rank keeps its own batch statistics
sync_batchnorm: false
use_distributed_sampler: true
