# @package _global_
# The full KBR model: flexible motion, randomised supports, learned K, AR-Aug.
method:
  fwd_pose: false
  rand_supp: true
  learn_K: true
  ar_aug: true
variant: base
group: kbr
