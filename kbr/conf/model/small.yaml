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
  encoder: regnetx_002
  pretrained: false
  learn_K: ${method.learn_K}
  out_scale: 0.01
  hidden: 256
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
log_images_every_n_steps: 100
channels_last: true
convention: ${recipe}
