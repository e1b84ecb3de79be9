# The embedded SlowTV-like procedural dataset, rendered on first use (about 20 s on 2 cores).
_target_: kbr.datamodule.VideoDataModule
name: synthetic
prepare:
  _target_: kbr.data.synthetic.ensure_synthetic_dataset
  _partial_: true
  root: ${data.root}
  seed: 0
  n_train_seqs: 12
  n_test_seqs: 4
  frames_per_seq: 64
  test_frames_per_seq: 12
  keep: 32          # keep the first 32 of every 40 frames: SlowTV-like gaps the loader must handle
  every: 40
  driving_fraction: 0.35
  val_fraction: 0.1
  version: 7        # 7: camera sway (6: sharper, shaded clouds at infinity, 5: soft clouds, 4: plain sky); bump whenever the renders change
dataset:
  _target_: kbr.data.shards.slowtv_dataset   # kbr.data.base.SlowTVDataset, or its shard twin (data.format)
  _partial_: true
  root: ${data.root}
  format: ${data.format}
  shards_root: ${data.shards_root}
  shard_options: ${data.shard_options}
  split: all
  shape: [96, 160]
  portrait_shape: [160, 96]
  max_offset: {natural: 5, driving: 1}   # hand-held video: wide gaps; automotive: +-1
  convention: ${recipe}
  name: synthetic
root: ${paths.data_dir}/synthetic_v${data.prepare.version}
# files: one file per frame under data.root; shards: the LitData shards `kbr-prepare shards slowtv
# --root <data.root> --out <data.shards_root>` wrote (docs/data.md#files-or-shards). The test split's
# ground-truth depth is always read from data.root.
format: files
shards_root: null      # a folder (read in place) or a URL: s3://..., gs://..., file:///lustre/...
# A URL is read through a node-local chunk cache shared by the node's ranks and workers, at most
# cache_gb GiB (least recently used chunks deleted); cache_dir null: $KBR_SHARD_CACHE or
# $TMPDIR/kbr-shard-cache, then one folder per URL. A frame that reads back wrong is retried
# `retries` times (the chunk re-opened, re-downloaded from a URL) before it is redrawn.
shard_options:
  cache_dir: null
  cache_gb: 50
  retries: 2
ref_shape: [96, 160]    # AR-Aug target pixel count
batch_size: 8
num_workers: 1
val_num_workers: null   # min(num_workers, 2)
seed: ${seed}
randomize_supports: ${method.rand_supp}
augment:
  _target_: kbr.augment.PhotometricAug
  p_flip: 0.5
  p_jitter: 0.5
  jitter_after_ar_aug: true    # after AR-Aug's resize (conf/data/kbr_mix.yaml)
  convention: ${recipe}
eval:
  n_pixels: 15360       # network input of about 96x160 pixels, aspect ratio kept
  min_depth: 0.001
  max_depth: 100
  aligns: [lsqr, median]
  # Learning curves (callbacks.periodic_eval): the first every_n_images test images (all 48 here) every
  # every_n_epochs epochs and at step 0, logged as zero_shot/synthetic/<align>/<metric>; null: off.
  # 1.1-1.4 s per evaluation on 2 CPU cores against 72 s per demo epoch, ~2 % (docs/configuration.md).
  every_n_epochs: 1
  every_n_images: 100
