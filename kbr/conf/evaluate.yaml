# `kbr-eval ckpt=PATH eval=NAME align=lsqr`: evaluate a checkpoint on a configured dataset.
# Exports the dataset's targets once (eval.targets), the checkpoint's predictions
# (<run>/predictions/<dataset>_<ckpt>.npz), then writes
# <run>/results/<dataset>_<ckpt>_<align>.yaml, where <run> = <root>/<experiment>/<variant>/<seed>
# is the folder holding checkpoints/<ckpt>.ckpt. protocol=corrected uses the same names in
# folders suffixed _corrected (targets_corrected/, predictions_corrected/, results_corrected/).
# `kbr-eval --help` explains these keys (conf/hydra/help/kbr_eval.yaml) and shows their defaults.
defaults:
  - eval: syns_val
  - paths: default
  - override hydra/help: kbr_eval
  - override hydra/job_logging: none   # kbr-eval logs to the terminal only, no .log file in the cwd
  - override hydra/hydra_logging: none
  - _self_

ckpt: ???               # path to a .ckpt written by kbr-train
align: lsqr             # lsqr | median | <float> | a list, e.g. [lsqr,median]
protocol: official      # official (as the published numbers) | corrected (the official code's errors fixed)
export: null            # null (metrics) | challenge (MDEC submission zip of the predictions, no metrics)
device: auto            # auto (cuda if available) | cpu | cuda | cuda:1
batch_size: 8           # images per network forward pass
loader_workers: 0       # image-decoding processes for the predictions
workers: null           # metric processes (null: the CPUs this job may use, affinity/SLURM_CPUS_PER_TASK; 1 below 16 images)
results_dir: null       # null: <run>/results (<run>/results_corrected for protocol=corrected)
eval_targets_dir: ${paths.data_dir}/targets   # read-only? targets go to $KBR_CACHE_DIR/targets or <run>/targets
reexport: false         # rebuild targets/predictions even when valid files exist
limit: null             # evaluate the first N images only (null: all; under KBR_SMOKE=1: 4)
progress: true          # progress bars

hydra:
  output_subdir: null
  run:
    dir: .
