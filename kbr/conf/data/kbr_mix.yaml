# The paper's training mix, drawn afresh every epoch: 30k SlowTV + 15k Mannequin Challenge +
# 15k KITTI Eigen-Benchmark, as the official loaders: every item drawn independently, one batch of
# each dataset in turn. Frames load at full resolution and AR-Aug crops and resizes them (to at
# most 384x640 pixels); without AR-Aug they load at the training size, as the official ablation.
_target_: kbr.datamodule.VideoDataModule
name: kbr_mix
dataset:
  _target_: kbr.data.mix.mixed_dataset
  _partial_: true
  datasets:
    # In the official order of the concatenated loader: one KITTI, one Mannequin, one SlowTV batch, ...
    kitti:
      _target_: kbr.data.shard_datasets.kitti_dataset   # files or shards: data.format
      _partial_: true
      root: ${paths.data_dir}/kitti_raw_sync
      format: ${data.format}
      shards_root: ${data.shards_root}/kitti
      shard_options: ${data.shard_options}
      split: eigen_benchmark
      shape: ${kbr.if:${method.ar_aug},[376,1242],[192,640]}
      val_shape: [192, 640]
      convention: ${recipe}
      name: kitti
    mannequin:
      _target_: kbr.data.shard_datasets.mannequin_dataset   # files or shards: data.format
      _partial_: true
      root: ${paths.data_dir}/MannequinChallenge
      format: ${data.format}
      shards_root: ${data.shards_root}/mannequin
      shard_options: ${data.shard_options}
      shape: ${kbr.if:${method.ar_aug},[720,1280],[384,640]}
      val_shape: [384, 640]
      max_offset: 5
      convention: ${recipe}
      name: mannequin
    slow_tv:
      _target_: kbr.data.shards.slowtv_dataset   # files or shards: data.format
      _partial_: true
      root: ${paths.data_dir}/slow_tv
      format: ${data.format}
      shards_root: ${data.shards_root}/slowtv
      shard_options: ${data.shard_options}
      split: all
      shape: ${kbr.if:${method.ar_aug},[720,1280],[384,640]}
      val_shape: [384, 640]
      max_offset: {natural: 5, underwater: 5, driving: 1}
      convention: ${recipe}
      name: slow_tv
# files: one file per frame; shards: all three from the LitData shards `kbr-prepare shards
# {slowtv,mannequin,kitti}` wrote into <data.shards_root>/{slowtv,mannequin,kitti} (docs/data.md#files-or-shards).
# One dataset from files, the others from shards: data.dataset.datasets.<name>.format=files.
format: files
shards_root: ${paths.data_dir}/shards   # a folder or a URL (s3://..., gs://...) holding slowtv/, mannequin/, kitti/
shard_options: {cache_dir: null, cache_gb: 50, retries: 2}   # a URL's node-local chunk cache, retries: conf/data/synthetic.yaml
samples_per_epoch: {kitti: 15000, mannequin: 15000, slow_tv: 30000}
replacement: true        # official: each item an independent draw (with replacement)
interleave: round_robin  # official: one batch of each dataset in turn
ref_shape: [384, 640]    # AR-Aug pixel budget for every batch (KITTI's 376x1242 frames become 256x864)
batch_size: 4
num_workers: 8
val_num_workers: null    # min(num_workers, 2): validation is a small share (the official code gives it 1)
seed: ${seed}
randomize_supports: ${method.rand_supp}
augment:
  _target_: kbr.augment.PhotometricAug
  p_flip: 0.5
  p_jitter: 0.5
  # Jitter the frames at the network size, after AR-Aug (4x fewer pixels than 720p; the input equals
  # the official order's within resampling noise, docs/fidelity.md); false: on the loaded frames.
  jitter_after_ar_aug: true
  convention: ${recipe}
val_mode: val
test_mode: null          # no single test split: the final weights are evaluated zero-shot instead
eval:
  # After training, last.ckpt is evaluated on these conf/eval datasets (results/<dataset>_last_<align>.yaml),
  # the ones of the paper's ablation table; a multirun then aggregates them into rank_delta.md.
  # Datasets not on disk are reported and skipped.
  datasets: [kitti_eigen_zhou, mc, syns_val]
  aligns: [lsqr, median]
  # Learning curves (callbacks.periodic_eval) on the first every_n_images images of each dataset above:
  # off here (preset=paper says why); every_n_epochs: N turns them on.
  every_n_epochs: null
  every_n_images: 100
