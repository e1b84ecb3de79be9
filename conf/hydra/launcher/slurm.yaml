# SLURM through Hydra's submitit launcher (pip install -e ".[slurm]"):
#   python train.py +experiment=ablate_araug seed=42,195,335 model=kbr trainer=gpu hydra/launcher=slurm -m
defaults:
  - submitit_slurm

timeout_min: 4320
gpus_per_node: 1
tasks_per_node: 1
cpus_per_task: 8
mem_gb: 64
nodes: 1
partition: null
name: ${hydra.job.name}
