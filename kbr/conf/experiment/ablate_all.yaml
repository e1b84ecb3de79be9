# @package _global_
# All four contributions removed.
method:
  fwd_pose: true
  rand_supp: false
  learn_K: false
  ar_aug: false
variant: none
group: ablate_all
