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
fwd_pose: ${method.fwd_pose}
min_depth: 0.1
max_depth: 100.0
lr: 5.0e-4
weight_decay: 1.0e-3
warmup_steps: 50
decay_fraction: 0.333
decay_factor: 0.1
log_images_every_n_steps: 100
channels_last: true
