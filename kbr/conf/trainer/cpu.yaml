_target_: lightning.Trainer
accelerator: cpu
devices: 1
num_nodes: 1
use_distributed_sampler: false   # the grouped batch sampler shards batches across ranks itself
max_epochs: 5
precision: 32
accumulate_grad_batches: 1
log_every_n_steps: 10
num_sanity_val_steps: 0
limit_val_batches: 4
gradient_clip_val: null
deterministic: false
plugins:
  - _target_: kbr.callbacks.AtomicCheckpointIO
