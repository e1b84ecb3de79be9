# `kbr-eval ckpt=PATH eval=NAME align=lsqr`: evaluate a checkpoint on a configured dataset.
# Exports the dataset's targets once (eval.targets), the checkpoint's predictions
# (<run>/predictions/<dataset>_<ckpt>.npz), then writes
# <run>/results/<dataset>_<ckpt>_<align>.yaml, where <run> = <root>/<experiment>/<variant>/<seed>
# is the folder holding checkpoints/<ckpt>.ckpt.
defaults:
  - eval: syns_val
  - paths: default
  - _self_

ckpt: ???               # path to a .ckpt written by kbr-train
align: lsqr             # lsqr | median | <float> | a list, e.g. [lsqr,median]
device: auto            # auto (cuda if available) | cpu | cuda | cuda:1
batch_size: 8
workers: null           # metric processes (default: all cores)
results_dir: null       # default: <run>/results
eval_targets_dir: ${paths.data_dir}/targets
reexport: false         # rebuild targets/predictions even when the files exist
progress: true

hydra:
  output_subdir: null
  run:
    dir: .
