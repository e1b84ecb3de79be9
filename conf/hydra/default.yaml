# Results land as <sweep>/<variant>/<seed>/results/*.yaml, the layout kbr-aggregate reads.
run:
  dir: ${paths.log_dir}/runs/${now:%Y-%m-%d_%H-%M-%S}/${variant}/${pad3:${seed}}
sweep:
  dir: ${paths.log_dir}/multirun/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${variant}/${pad3:${seed}}
job:
  chdir: false
callbacks:
  aggregate:
    _target_: kbr.hydra_callbacks.AggregateSweep
    metrics: [AbsRel, F-Score (10), "$\\delta_{.25}$", RMSE]
    baseline: base
    align: lsqr
