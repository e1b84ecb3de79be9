# @package _global_
# The paper's scale, as the official code trained it: pretrained ConvNeXt-B depth and ConvNeXt-T
# pose networks, the SlowTV + Mannequin + KITTI mix at full resolution with AR-Aug, 60 epochs of
# batch 4 accumulated over 2 batches, zero-shot evaluation on the ablation table's datasets.
# Usage: README.md, Experiments (one row of the paper's table on SLURM, the full model on one GPU).
defaults:
  - override /model: kbr
  - override /data: kbr_mix
  - override /trainer: gpu

# The official batch of 8 (4 per GPU x 2 accumulated, official default.yaml) on any cluster shape: 4 x 2
# on 1 GPU, 4 x 1 on 2, 2 x 1 on 4, 1 x 1 on 8; other device counts stop with the ones that work.
global_batch: 8
trainer:
  # Official: cudnn.benchmark on. AR-Aug gives ~21 distinct input shapes, each autotuned once, then reused.
  benchmark: true
matmul_precision: high          # official cfg: TF32 matmuls on Ampere and newer GPUs
checkpoint_every_n_steps: 1000   # about every 10 minutes on one GPU: requeued jobs lose little
data:
  eval:
    # Learning curves during training (callbacks.periodic_eval) off: their cost on a GPU (100 images of
    # each zero-shot dataset per evaluation) is not measured yet against the rule that they take at most
    # ~5 % of an epoch. data.eval.every_n_epochs=1 turns them on.
    every_n_epochs: null
