# @package _global_
# KBR_SMOKE=1 with the paper's mix: a few items per dataset at tiny sizes (network inputs at least 64 px a side, multiples of
# 32, as the decoder's padding needs), the
# zero-shot evaluation on the first images of whatever of data.eval.datasets is on disk.
defaults:
  - common
data:
  dataset:
    datasets:
      kitti: {shape: "${kbr.if:${method.ar_aug},[64,208],[64,192]}", val_shape: [64, 192]}
      mannequin: {shape: "${kbr.if:${method.ar_aug},[72,128],[64,96]}", val_shape: [64, 96]}
      slow_tv: {shape: "${kbr.if:${method.ar_aug},[72,128],[64,96]}", val_shape: [64, 96]}
  samples_per_epoch: {kitti: 4, mannequin: 4, slow_tv: 4}
  ref_shape: [64, 96]
  batch_size: 2
  num_workers: 0
# The paper's accumulation of 2 (preset=paper: global_batch 8 at batch 4) at the smoke's batch of 2.
global_batch: 4
