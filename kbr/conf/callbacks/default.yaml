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
# Learning curves with ground truth (kbr/periodic_eval.py): at step 0 and every data.eval.every_n_epochs
# epochs, the depth network on the first data.eval.every_n_images images of the data's test split and of
# each data.eval.datasets entry, logged as zero_shot/<dataset>/<align>/<metric> (rank 0; the RNG streams
# restored: the weights are bit-identical to a run without it). every_n_epochs null or 0: off.
periodic_eval:
  _target_: kbr.periodic_eval.PeriodicEval
  every_n_epochs: ${oc.select:data.eval.every_n_epochs,null}
  n_images: ${oc.select:data.eval.every_n_images,100}
  paths: ${paths}           # the conf/eval datasets' folders
  at_start: true            # also at step 0 of a fresh run: the curve's start
# The pose network's learned K (method.learn_K=true; kbr/learned_intrinsics.py): at every checkpoint and at the
# end, per training sequence (up to max_sequences per dataset, the median over pairs_per_sequence frame pairs),
# <checkpoints>/intrinsics_learned.txt (normalised and in pixels) and K_learned/{fx,fy,cx,cy} in the logs.
learned_intrinsics:
  _target_: kbr.learned_intrinsics.LearnedIntrinsics
  dirpath: ${paths.output_dir}/checkpoints
  pairs_per_sequence: 8
  max_sequences: 8
