# Several GPUs / nodes. The grouped batch sampler already splits batches across ranks.
defaults:
  - gpu
  - _self_
devices: -1
num_nodes: 1
strategy: ddp
use_distributed_sampler: false
sync_batchnorm: false
