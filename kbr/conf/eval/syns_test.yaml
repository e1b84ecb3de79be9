# SYNS-Patches test (775).
name: syns_test
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/syns_patches
shape: [192, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 100
crop: null
metrics: [eigen, benchmark, pointcloud, ibims]
targets: ${eval_targets_dir}/${eval.name}.npz
