# @package _global_
# Leave-one-out: fixed k = +-1 support frames.
method:
  fwd_pose: false
  rand_supp: false
  learn_K: true
  ar_aug: true
variant: no_rand_supp
group: ablate_rand_supp
