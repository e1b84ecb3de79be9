# @package _global_
# Leave-one-out: the pose network is forced to predict forward motion.
method:
  fwd_pose: true
  rand_supp: true
  learn_K: true
  ar_aug: true
variant: fwd
group: ablate_fwd_pose
