# DIODE val indoors (325).
name: diode_indoors
dataset:
  _target_: kbr.eval.datasets.create_eval_dataset
  name: ${eval.name}
  root: ${paths.data_dir}/DIODE
shape: [480, 640]          # network input (h, w), as the official predictor
min_depth: 0.001
max_depth: 150
crop: null
metrics: [eigen, benchmark]
targets: ${eval_targets_dir}/${eval.name}.npz
