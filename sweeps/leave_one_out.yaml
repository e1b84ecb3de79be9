# W&B sweep over the leave-one-out ablation and three seeds (grid: 6 x 3 runs).
#   wandb sweep sweeps/leave_one_out.yaml && wandb agent <entity>/kbr/<sweep-id>
# Add "model=kbr", "trainer=gpu" (and the real data mix) to `command` for the paper's runs.
program: train.py
method: grid
metric:
  name: val/loss
  goal: minimize
parameters:
  +experiment:
    values: [kbr, ablate_fwd_pose, ablate_rand_supp, ablate_learn_K, ablate_araug, ablate_all]
  seed:
    values: [42, 195, 335]
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
