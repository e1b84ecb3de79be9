# NYUD-v2 official test (654), with the NYU-D border crop.
name: nyud
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/NYUD_v2
shape: [384, 640]          # network input (h, w)
min_depth: 0.001
max_depth: 100
crop: nyud
metrics: [eigen, benchmark]
targets: ${eval_targets_dir}/${eval.name}.npz
