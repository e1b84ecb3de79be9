# NYUD-v2 official test (654), with the NYU-D crop (protocol=official applies the Garg fractions, as the official code).
name: nyud
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/NYUD_v2
shape: [480, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 100
crop: nyud
metrics: [eigen, benchmark]
targets: ${eval_targets_dir}/${eval.name}.npz
