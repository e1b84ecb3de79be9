# @package _global_
# KBR_SMOKE=1 with the paper's networks: the smallest ConvNeXt (same timm family, code path and
# decoder; 3.4M parameters instead of 88M + 28M, which take 10 s just to initialise on a CPU).
model:
  depth_net: {encoder: convnext_atto}
  pose_net: {encoder: convnext_atto}
