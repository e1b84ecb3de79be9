# Several GPUs / nodes. The grouped batch sampler already splits batches across ranks.
defaults:
  - gpu
  - _self_
devices: -1          # all GPUs of the node; with hydra/launcher=slurm give the number (trainer.devices=4)
num_nodes: 1
strategy: ddp
sync_batchnorm: false
