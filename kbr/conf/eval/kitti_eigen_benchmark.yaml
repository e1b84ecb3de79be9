# KITTI Eigen-Benchmark test (652), improved ground truth.
name: kitti_eigen_benchmark
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/kitti_raw_sync
  depth_root: ${paths.data_dir}/kitti_depth_annotated
shape: [192, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 100
crop: null
metrics: [eigen, benchmark, pointcloud]
targets: ${eval_targets_dir}/${eval.name}.npz
