# The paper's training mix, drawn afresh every epoch: 30k SlowTV + 15k Mannequin Challenge +
# 15k KITTI Eigen-Benchmark. Batches are single-dataset and interleaved.
_target_: kbr.datamodule.VideoDataModule
name: kbr_mix
dataset:
  _target_: kbr.data.mix.mixed_dataset
  _partial_: true
  datasets:
    slow_tv:
      _target_: kbr.data.base.SlowTVDataset
      _partial_: true
      root: ${paths.data_dir}/slow_tv
      split: all
      shape: [384, 640]
      max_offset: {natural: 5, underwater: 5, driving: 1}
      name: slow_tv
    mannequin:
      _target_: kbr.data.mannequin.MannequinDataset
      _partial_: true
      root: ${paths.data_dir}/MannequinChallenge
      shape: [384, 640]
      max_offset: 5
      name: mannequin
    kitti:
      _target_: kbr.data.kitti.KittiRawDataset
      _partial_: true
      root: ${paths.data_dir}/kitti_raw_sync
      split: eigen_benchmark
      shape: [192, 640]
      name: kitti
samples_per_epoch: {slow_tv: 30000, mannequin: 15000, kitti: 15000}
ref_shape: null          # AR-Aug keeps each batch's own pixel count (384x640 or 192x640)
batch_size: 4
num_workers: 8
seed: ${seed}
randomize_supports: ${method.rand_supp}
augment:
  _target_: kbr.augment.PhotometricAug
  p_flip: 0.5
  p_jitter: 0.5
val_mode: val
test_mode: null          # no single test split: the final weights are evaluated zero-shot instead
eval:
  # After training, last.ckpt is evaluated on these conf/eval datasets (results/<dataset>_last_<align>.yaml),
  # the ones of the paper's ablation table; a multirun then aggregates them into rank_delta.md.
  # Datasets not on disk are reported and skipped.
  datasets: [kitti_eigen_zhou, mc, syns_val]
  aligns: [lsqr, median]
