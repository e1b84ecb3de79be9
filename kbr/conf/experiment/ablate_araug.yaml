# @package _global_
# Leave-one-out: no aspect-ratio augmentation.
method:
  fwd_pose: false
  rand_supp: true
  learn_K: true
  ar_aug: false
variant: no_ar_aug
group: ablate_araug
