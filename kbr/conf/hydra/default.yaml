# Results land as <sweep>/<variant>/<seed>/results/*.yaml, the layout kbr-aggregate reads; a multirun
# that also sweeps other keys (model.lr=1e-4,3e-4) adds a level: <sweep>/<variant>/model.lr=0.0001/<seed>.
run:
  dir: ${paths.log_dir}/runs/${now:%Y-%m-%d_%H-%M-%S}/${variant}/${pad3:${seed}}
sweep:
  dir: ${paths.log_dir}/multirun/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${variant}/${kbr.run_tag:${hydra.sweep.dir},${hydra.overrides.task}}${pad3:${seed}}
job:
  chdir: false
callbacks:
  # Records which keys the multirun sweeps: distinct override sets get distinct run folders.
  swept_keys:
    _target_: kbr.sweep.callbacks.RecordSweptKeys
  # Rebuilds <sweep>/rank_delta.{md,csv} after every job (also failed ones, also on SLURM nodes)
  # and at the end of the multirun; `kbr-aggregate SWEEP --write` does the same at any time.
  aggregate:
    _target_: kbr.sweep.callbacks.AggregateSweep
    metrics: [AbsRel, F-Score (10), "$\\delta_{.25}$"]   # the paper's Rank/Δ columns
    datasets: null          # null: every dataset with results (training evaluates data.eval.datasets)
    baseline: base
    align: lsqr
    ckpt: last
    with_published: false   # true: add the paper's rows `KBR paper: <variant>` (+ † outside its seed spread)
    slurm_after: false      # true (hydra/launcher=slurm): the first job also submits an afterany aggregation job
    sbatch_args: []         # for that job, e.g. ["--partition=cpu", "--account=mylab"]
    report: true            # at the end of the multirun: <sweep>/report/index.html (kbr-report), figures on W&B
