# @package _global_
# KBR_SMOKE=1 with your own videos (data=videos): tiny frames, whatever the preset.
defaults:
  - common
data:
  dataset: {shape: [64, 96], portrait_shape: [96, 64], val_shape: [64, 96], val_portrait_shape: [96, 64]}
  ref_shape: [64, 96]
  batch_size: 2
  num_workers: 0
