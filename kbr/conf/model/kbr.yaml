# The paper's networks: ConvNeXt-B depth, ConvNeXt-T pose, ImageNet-1k weights (the tags pin what
# the official code loaded with timm 0.6; untagged names resolve to other weights in timm >= 1.0).
_target_: kbr.module.KBRModule
depth_net:
  _target_: kbr.nets.DepthNet
  encoder: convnext_base.fb_in1k
  pretrained: true
  num_scales: 4
  decoder_channels: [16, 32, 64, 128, 256]
pose_net:
  _target_: kbr.nets.PoseNet
  encoder: convnext_tiny.fb_in1k
  pretrained: true
  learn_K: ${method.learn_K}
  out_scale: 0.01
  hidden: 256
  convention: ${recipe}
fwd_pose: ${method.fwd_pose}
min_depth: 0.1
max_depth: 100.0
lr: 1.0e-4
weight_decay: 1.0e-3
scheduler:              # official: LinearLR(x0.1 -> x1 over 4 epochs) chained with StepLR(40, 0.1), per epoch
  interval: epoch
  warmup: 4
  warmup_start: 0.1
  step_size: 40
  gamma: 0.1
log_images_every_n_steps: 1000
channels_last: true
# torch.compile on the networks and the photometric loss (CPU and CUDA); benchmarks/train_step.py --compile measures it.
compile: false
compile_backend: inductor   # torch.compile's backend; aot_eager traces without generating kernels (debugging)
convention: ${recipe}
