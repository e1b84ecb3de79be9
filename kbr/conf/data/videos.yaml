# Your own videos, trained on alone (docs/own-video.md): a SlowTV-layout root that `kbr-slowtv build
# --intrinsics learned` made from them, whose camera intrinsics are unknown. Train it with learned K
# (method.learn_K=true, the default); with method.learn_K=false training refuses to start. The sizes here
# are the CPU demo's (preset=demo); preset=paper's are in conf/data_scale/videos_paper.yaml.
_target_: kbr.datamodule.VideoDataModule
name: videos
dataset:
  # Files, or the shards `kbr-prepare shards slowtv --root <data.root> --out <data.shards_root>` wrote
  # (data.format=shards; docs/data.md#files-or-shards): they keep the unknown K as unknown.
  _target_: kbr.data.shards.slowtv_dataset
  _partial_: true
  root: ${data.root}
  format: ${data.format}
  shards_root: ${data.shards_root}
  shard_options: ${data.shard_options}
  split: all
  shape: [96, 160]
  portrait_shape: [160, 96]     # a phone held upright
  val_shape: null               # null: validation frames load at shape / portrait_shape too
  val_portrait_shape: null
  # The category of each video (categories.txt, from --category / --category-file) sets its support
  # offsets, as in the paper's mix (conf/data/kbr_mix.yaml): driving +-1, the others +-1..5.
  max_offset: {natural: 5, underwater: 5, driving: 1}
  convention: ${recipe}
  name: videos
root: ${paths.data_dir}/videos
format: files
shards_root: null
shard_options: {cache_dir: null, cache_gb: 50, retries: 2}   # a URL's node cache, retries: conf/data/synthetic.yaml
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
  jitter_after_ar_aug: true
  convention: ${recipe}
val_mode: val
test_mode: null         # a user's video has no ground-truth depth: no final evaluation on it
eval:
  # Zero-shot evaluation of the final weights on conf/eval datasets, as with data=kbr_mix: none unless
  # asked for (data.eval.datasets=[syns_val], datasets on disk).
  datasets: []
  aligns: [lsqr, median]
  every_n_epochs: null  # learning curves with ground truth need eval datasets (docs/configuration.md)
  every_n_images: 100
