# @package _global_
# KBR_SMOKE=1 with the embedded data: a tiny render (seconds) in its own folder, tiny frames.
defaults:
  - common
data:
  root: ${paths.data_dir}/synthetic_v${data.prepare.version}_smoke
  prepare: {n_train_seqs: 2, n_test_seqs: 2, frames_per_seq: 10, test_frames_per_seq: 3, keep: 6, every: 8}
  dataset: {shape: [64, 96], portrait_shape: [96, 64]}
  ref_shape: [64, 96]
  batch_size: 2
  num_workers: 0
  eval: {n_pixels: 6144}
