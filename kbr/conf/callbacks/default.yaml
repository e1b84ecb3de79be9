# `last.ckpt` every epoch and every N optimizer steps (kept with the one before as `last.prev.ckpt`),
# for resuming; `best.ckpt` by validation loss.
last_checkpoint:
  _target_: kbr.callbacks.LastCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  every_n_steps: ${checkpoint_every_n_steps}
# SIGUSR2 (submitit's warning before a time limit or preemption): save last.ckpt after the current
# step, then let submitit requeue the job.
checkpoint_on_signal:
  _target_: kbr.callbacks.CheckpointOnSignal
  dirpath: ${paths.output_dir}/checkpoints
  signal_name: SIGUSR2
  requeue: ${slurm_requeue}   # scontrol: this callback requeues the job itself
best_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best
  monitor: val/loss
  mode: min
  save_top_k: 1
  save_last: false
  auto_insert_metric_name: false
  enable_version_counter: false
# Rich progress bar; its metrics are read every log_every_n_steps batches (each read is a host sync).
progress:
  _target_: kbr.callbacks.ProgressBar
