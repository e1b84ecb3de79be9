# Small CPU configuration: tiny encoders from scratch (no downloads), higher learning rate.
_target_: kbr.module.KBRModule
depth_net:
  _target_: kbr.nets.DepthNet
  encoder: resnet10t
  pretrained: false
  num_scales: 4
  decoder_channels: [8, 16, 32, 64, 128]
pose_net:
  _target_: kbr.nets.PoseNet
  encoder: flow_pyramid   # a fixed correlation stem (kbr/nets/flow.py): the flow, not the frames
  pretrained: false
  learn_K: ${method.learn_K}
  out_scale: 0.05        # x5 the official 0.01: from scratch its rotations stayed 4.7x too small (seed 42)
  hidden: 32
  head: grid              # an MLP on an 8x8 grid of the flow: where it moves, not only how much
  grid: [8, 8]
  head_width: 256
  zero_init_pose: true    # the motion starts at the identity (random rotations at 0.05 drag the learned focal short)
  convention: ${recipe}
fwd_pose: ${method.fwd_pose}
min_depth: 0.1
max_depth: 100.0
lr: 5.0e-4
weight_decay: 1.0e-3
scheduler:              # the official shape in steps: a short warm-up, x0.1 for about the last epoch
  interval: step
  warmup: 50
  warmup_start: 0.1
  step_size: 330
  gamma: 0.1
# The learned-K heads get no gradient for the first N optimiser steps (their initial output is used).
# 0: from the start. 200 held seed 2's fx/W at 0.70 that long; by step 330 it was 0.50 all the same.
K_frozen_steps: 0
log_images_every_n_steps: 100
channels_last: true
# torch.compile on the networks and the photometric loss (CPU and CUDA); benchmarks/train_step.py --compile measures it.
compile: false
compile_backend: inductor   # torch.compile's backend; aot_eager traces without generating kernels (debugging)
convention: ${recipe}
