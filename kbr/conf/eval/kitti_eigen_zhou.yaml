# KITTI Eigen-Zhou test (700), improved ground truth. No Eigen crop: the corrected LiDAR needs none.
name: kitti_eigen_zhou
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/kitti_raw_sync
  depth_root: ${paths.data_dir}/kitti_depth_annotated   # only if not merged into the raw tree
shape: [192, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 100
crop: null
metrics: [eigen, benchmark, pointcloud]
targets: ${eval_targets_dir}/${eval.name}.npz
