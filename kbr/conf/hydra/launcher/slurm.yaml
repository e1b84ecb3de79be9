# SLURM through Hydra's submitit launcher (pip install -e ".[slurm]"). The paper's leave-one-out row:
#   python train.py +experiment=ablate_araug preset=paper seed=42,195,335 -m hydra/launcher=slurm \
#       hydra.launcher.partition=gpu hydra.launcher.account=mylab
#
# Requeue is owned by submitit (slurm_requeue=submitit in train.yaml; Lightning's auto-requeue is off):
# SLURM sends SIGUSR2 `signal_delay_s` before the time limit (or on preemption), kbr saves last.ckpt
# after the current step (CheckpointOnSignal), submitit requeues the job, and the requeued job resumes
# exactly where it stopped, in its own folder. The launching process keeps waiting for it.
defaults:
  - submitit_slurm

timeout_min: 720            # 12 h fits most GPU partitions; requeues carry longer runs
max_num_timeout: 20         # time-limit requeues per job (preemptions are not counted); 0 fails at the first
signal_delay_s: 300         # warning before the limit: enough for a step and a checkpoint
partition: null
account: null
qos: null
constraint: null
comment: null
exclude: null
nodes: ${trainer.num_nodes}
tasks_per_node: ${kbr.slurm_tasks:${trainer.devices}}               # one task per device (DDP ranks)
gpus_per_node: ${kbr.slurm_gpus:${trainer.accelerator},${trainer.devices}}
cpus_per_task: ${oc.select:smoke.slurm.cpus_per_task,10}   # data.num_workers (8 at paper scale) + the training process + 1
mem_gb: ${kbr.slurm_mem:${oc.select:smoke.slurm.mem_gb,64},${trainer.devices}}   # per device, x the devices of a node
array_parallelism: 18       # the whole leave-one-out grid (6 variants x 3 seeds) at once
# Shell lines run before the job. The first two preload tcmalloc (kbr/allocator.sh; the P1 training step
# 1.76 s against 2.09-2.50 s with glibc malloc; KBR_ALLOCATOR=glibc|jemalloc at submission picks another,
# a missing library only warns). Keep them when adding your own, e.g.
#   hydra.launcher.setup='[module load cuda/12.4,export KBR_ALLOCATOR=tcmalloc,. /path/to/kbr/allocator.sh]'
setup:
  - export KBR_ALLOCATOR=${oc.env:KBR_ALLOCATOR,tcmalloc}
  - . ${kbr.package_dir:}/allocator.sh || exit 2
additional_parameters:
  requeue: true             # sbatch --requeue: clusters with JobRequeue=0 refuse requeues otherwise
name: ${hydra.job.name}
