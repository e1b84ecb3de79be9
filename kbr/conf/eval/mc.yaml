# Mannequin Challenge test (1000), COLMAP depth.
name: mc
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/MannequinChallenge
shape: [384, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 100
crop: null
metrics: [eigen, benchmark, pointcloud]
targets: ${eval_targets_dir}/${eval.name}.npz
