# The paper's configuration: pretrained ConvNeXt-B depth, ConvNeXt-T pose (Implementation Details).
_target_: kbr.module.KBRModule
depth_net:
  _target_: kbr.nets.DepthNet
  encoder: convnext_base
  pretrained: true
  num_scales: 4
  decoder_channels: [16, 32, 64, 128, 256]
pose_net:
  _target_: kbr.nets.PoseNet
  encoder: convnext_tiny
  pretrained: true
  learn_K: ${method.learn_K}
  out_scale: 0.01
  hidden: 256
fwd_pose: ${method.fwd_pose}
min_depth: 0.1
max_depth: 100.0
lr: 1.0e-4
weight_decay: 1.0e-3
warmup_steps: 1500
decay_fraction: 0.333    # x0.1 for the final 20 of 60 epochs
decay_factor: 0.1
log_images_every_n_steps: 1000
channels_last: true
