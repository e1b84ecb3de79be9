# @package _global_
# data=videos at preset=paper's scale (train.yaml composes conf/data_scale/<data>_<preset>.yaml when there
# is one): frames load as the paper's SlowTV does, at 720p for AR-Aug (else at the network size) and
# at 384x640 for validation, 4 per batch (preset=paper's global batch of 8: accumulated over 2).
data:
  dataset:
    shape: ${kbr.if:${method.ar_aug},[720,1280],[384,640]}
    portrait_shape: ${kbr.if:${method.ar_aug},[1280,720],[640,384]}
    val_shape: [384, 640]
    val_portrait_shape: [640, 384]
  ref_shape: [384, 640]
  batch_size: 4
  num_workers: 8
