# @package _global_
# KBR_SMOKE=1 with the paper's mix: a few items per dataset at tiny sizes (multiples of 32), the
# zero-shot evaluation as configured (on whatever of data.eval.datasets is on disk).
defaults:
  - common
data:
  dataset:
    datasets:
      kitti: {shape: "${kbr.if:${method.ar_aug},[64,192],[32,96]}", val_shape: [32, 96]}
      mannequin: {shape: "${kbr.if:${method.ar_aug},[72,128],[64,96]}", val_shape: [64, 96]}
      slow_tv: {shape: "${kbr.if:${method.ar_aug},[72,128],[64,96]}", val_shape: [64, 96]}
  samples_per_epoch: {kitti: 4, mannequin: 4, slow_tv: 4}
  ref_shape: [64, 96]
  batch_size: 2
  num_workers: 0
