# @package _global_
# KBR_SMOKE=1, every scale: the whole pipeline (data, training, checkpoints, evaluation, results,
# sweep table, SLURM submission) in about a minute, like Lightning's fast_dev_run. Overrides on the
# command line still win. The numbers it gives mean nothing; they only show that everything runs.
smoke:
  enabled: true
  slurm: {cpus_per_task: 1, mem_gb: 4}   # read by hydra/launcher=slurm: fits a small CPU node
trainer:
  accelerator: ${kbr.smoke_accelerator:}  # the GPU where there is one, else the CPU (preset=paper asks for a GPU)
  max_epochs: 2
  limit_train_batches: 2
  limit_val_batches: 1
  log_every_n_steps: 1
model:
  # No downloads: pretrained weights need the internet; a smoke run checks the code, not the weights.
  depth_net: {pretrained: false}
  pose_net: {pretrained: false}
checkpoint_every_n_steps: 1
data:
  eval: {every_n_images: 4}   # the learning curves' evaluations, when on: a few images, as kbr-eval's limit
