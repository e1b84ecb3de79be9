# Main training config. Scale is chosen by the groups (the defaults are the small CPU demo on the
# embedded synthetic dataset); the method is chosen by `method` (experiments override it).
defaults:
  - data: synthetic
  - model: small
  - aug: default
  - loss: default
  - trainer: cpu
  - logger: wandb
  - callbacks: default
  - paths: default
  - hydra: default
  - _self_
  - preset: demo      # preset=paper: the paper's scale (model, data mix, trainer, evaluation); after _self_ so it may set top-level keys
  - optional data_scale: ${data}_${preset}   # a data config's sizes at a preset's scale (conf/data_scale/videos_paper.yaml)
  - smoke: ${kbr.smoke:${data}}   # KBR_SMOKE=1: every budget shrunk (conf/smoke/<data>.yaml); otherwise smoke/off
  - smoke/model: ${kbr.smoke:${model}}   # ... and the networks (conf/smoke/model/<model>.yaml)

# The four contributions ablated in the paper. Each is read by exactly one piece of code.
method:
  fwd_pose: false     # true: always predict forward motion (automotive convention)
  rand_supp: true     # false: fixed k = +-1 support frames
  learn_K: true       # false: use the dataset intrinsics
  ar_aug: true        # false: no aspect-ratio augmentation

# official: K and pixel conventions as the official code trained the published models;
# corrected: exact ones (see kbr/geometry.py and the table in docs/fidelity.md).
recipe: official

variant: base         # results-folder name, as in the published results (base, fwd, no_ar_aug, ...)
group: kbr            # W&B group of the runs of one experiment
seed: 42
evaluate: true        # evaluate the final weights on the data's test split
resume: true          # resume from <output_dir>/checkpoints/last.ckpt when it exists
ckpt_path: null
init_from: null       # weights-only start from a kbr or official KBR checkpoint (fine-tuning); the optimiser starts fresh
checkpoint_every_n_steps: 50     # also refresh last.ckpt every N optimizer steps (preset=paper: 1000)
# Samples per optimiser step over all devices (per-device batch x devices x nodes x accumulation): when
# set, data.batch_size (the largest per-device batch to use) and trainer.accumulate_grad_batches follow
# the world size (kbr.train.split_global_batch); null: both stay as configured. preset=paper: 8.
global_batch: null
matmul_precision: highest
# glibc's malloc keeps freed blocks for reuse instead of unmapping them (kbr/malloc.py): the CPU demo's
# step 1.3x faster, the same numbers; the resident memory stays at its peak.
keep_freed_memory: true
# Who requeues a SLURM job that is preempted or hits its time limit: submitit (hydra/launcher=slurm,
# it answers SIGUSR2 with a requeue; Lightning's auto-requeue is off), scontrol (plain sbatch scripts
# such as docker/kbr.sbatch: on SIGUSR2 kbr saves last.ckpt after the step, runs `scontrol requeue`
# and exits) or lightning (SLURMEnvironment(auto_requeue=True) answers SIGUSR1 mid-step).
slurm_requeue: submitit
