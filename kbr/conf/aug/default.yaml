# Drawn once per training batch by the sampler, applied in the data-loader workers.
aspect_ratio:
  _target_: kbr.augment.AspectRatioAug
  enabled: ${method.ar_aug}   # disabled: frames are still resized to ref_shape's pixel count (official)
  p: 0.7
  ref_shape: ${data.ref_shape}
  min_coverage: 0.5
  max_coverage: 1.0
  crop_fraction: 0.8          # crops are resized to at most 80% of ref_shape's pixels
  multiple: 32
  convention: ${recipe}
