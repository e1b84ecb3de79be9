aspect_ratio:
  _target_: kbr.augment.AspectRatioAug
  enabled: ${method.ar_aug}
  p: 0.7
  ref_shape: ${data.ref_shape}
  min_coverage: 0.5
  multiple: 32
