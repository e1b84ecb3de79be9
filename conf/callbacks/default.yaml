# `last.ckpt` every epoch (and every N steps when set), for resuming; `best.ckpt` by validation loss.
# Two callbacks, because ModelCheckpoint(save_last=True) only refreshes last.ckpt when a top-k
# checkpoint is written, which would make a resume lose every epoch that did not improve.
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  every_n_train_steps: ${checkpoint_every_n_steps}
  save_on_train_epoch_end: true
  enable_version_counter: false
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
progress:
  _target_: lightning.pytorch.callbacks.RichProgressBar
