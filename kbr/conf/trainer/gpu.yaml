# One GPU, the paper's schedule (60 epochs, batch 4). fp32 by default; bf16-mixed is safe because
# view synthesis and SSIM always run in fp32.
_target_: lightning.Trainer
accelerator: gpu
devices: 1
num_nodes: 1
use_distributed_sampler: false   # the grouped batch sampler shards batches across ranks itself
max_epochs: 60
precision: 32
accumulate_grad_batches: 1
log_every_n_steps: 50
num_sanity_val_steps: 0
limit_val_batches: 200
gradient_clip_val: null
benchmark: false         # cudnn autotuning per input shape; preset=paper turns it on (official)
plugins:
  - _target_: kbr.callbacks.AtomicCheckpointIO
