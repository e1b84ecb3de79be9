# The embedded procedural dataset's test sequences (rendered on first use): a CPU-sized check.
name: synthetic
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/synthetic_v7
shape: [96, 160]          # network input (h, w)
min_depth: 0.001
max_depth: 100
crop: null
metrics: [eigen, benchmark, pointcloud]
targets: ${eval_targets_dir}/synthetic_v7.npz
