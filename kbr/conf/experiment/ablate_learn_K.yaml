# @package _global_
# Leave-one-out: fixed (dataset) intrinsics instead of learned ones.
method:
  fwd_pose: false
  rand_supp: true
  learn_K: false
  ar_aug: true
variant: no_learn_K
group: ablate_learn_K
