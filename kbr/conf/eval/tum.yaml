# TUM RGB-D dynamic sequences (2500 pairs).
name: tum
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/TUM_RGBD
shape: [480, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 100
crop: null
metrics: [eigen, benchmark]
targets: ${eval_targets_dir}/${eval.name}.npz
