# One W&B run per job (resumed across requeues via <output_dir>/wandb_run_id); see kbr/tracking.py.
# Group: the sweep (multirun: the sweep folder's name; wandb agent: the sweep id; single run: `group`).
# WANDB_MODE=offline|disabled is honoured; with no credentials it logs offline and says so.
_target_: kbr.tracking.make_wandb_logger
project: kbr
entity: null
group: ${group}
job_type: ${variant}
name: ${variant}-${pad3:${seed}}
save_dir: ${paths.output_dir}
sweep_dir: ${hydra:sweep.dir}     # a job folder inside it = part of a multirun: group = its name
tags: []
config_for_tags:
  variant: ${variant}
  seed: ${seed}
  group: ${group}
  experiment: ${hydra:runtime.choices.experiment}
  preset: ${hydra:runtime.choices.preset}
  model: ${hydra:runtime.choices.model}
  data: ${hydra:runtime.choices.data}
  trainer: ${hydra:runtime.choices.trainer}
  method: ${method}
log_model: false
