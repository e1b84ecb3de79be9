# DDAD val, CAMERA_01, first 1000 samples; LiDAR up to 250 m.
name: ddad
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/DDAD
  max_items: 1000
shape: [416, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 250
crop: null
metrics: [eigen, benchmark, pointcloud]
targets: ${eval_targets_dir}/${eval.name}.npz
