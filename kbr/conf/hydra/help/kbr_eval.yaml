# `kbr-eval --help`: what each key of conf/evaluate.yaml does; its defaults follow, as composed.
app_name: kbr-eval
header: |
  usage: kbr-eval ckpt=PATH eval=NAME [align=lsqr] [key=value ...]

  Evaluates a kbr or official KBR checkpoint on a dataset config (conf/eval/NAME.yaml): exports
  the dataset's targets once (eval.targets, shared by concurrent jobs), the checkpoint's
  predictions (<run>/predictions/<dataset>_<ckpt>.npz), then writes
  <run>/results/<dataset>_<ckpt>_<align>.yaml next to <run>/checkpoints/<ckpt>.ckpt.
  Exported .npz arrays are evaluated with kbr-eval-arrays --preds ... --targets ...
footer: |
  Examples:
    kbr-eval ckpt=outputs/runs/<date>/base/042/checkpoints/last.ckpt eval=syns_val align=lsqr
    kbr-eval ckpt=PATH eval=kitti_eigen_zhou align=[lsqr,median] protocol=corrected
    kbr-eval ckpt=PATH eval=syns_test export=challenge       # MDEC submission zip, no metrics
  kbr-eval ... --cfg job prints the composed config; --hydra-help shows Hydra's own flags.
template: |
  ${hydra.help.header}
  == Keys (key=value) ==
    ckpt=PATH            path to a .ckpt written by kbr-train, or an official KBR checkpoint (required)
    eval=NAME            the dataset config in conf/eval (listed below)
    align=A              lsqr | median | <float> scale | a list, e.g. [lsqr,median]: one results file each
    protocol=P           official (as the published numbers) | corrected (the official code's errors fixed;
                         every folder gets a _corrected suffix)
    export=E             null (metrics) | challenge (MDEC submission zip of the predictions, no metrics)
    device=D             auto (cuda if available) | cpu | cuda | cuda:1
    batch_size=N         images per network forward pass
    loader_workers=N     image-decoding processes for the predictions
    workers=N            metric processes (null: the CPUs this job may use; 1 below 16 images)
    results_dir=DIR      null: <run>/results (<run>/results_corrected for protocol=corrected)
    eval_targets_dir=DIR where exported targets live (default: <data_dir>/targets)
    reexport=BOOL        rebuild targets and predictions even when valid files exist
    limit=N              evaluate the first N images only (null: all; under KBR_SMOKE=1: 4)
    progress=BOOL        progress bars
    paths.data_dir=DIR   where the datasets are (default: $$KBR_DATA_DIR, else ./data)

  == Config groups (kbr-eval reads eval= and paths=; the others are kbr-train's) ==
  $APP_CONFIG_GROUPS

  == Defaults (the composed config) ==
  $CONFIG
  ${hydra.help.footer}
