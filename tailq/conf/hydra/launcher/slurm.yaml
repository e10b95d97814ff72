# Sweep jobs as one SLURM job array (pip install 'tailq[slurm]'): one job per sweep point, each
# on one GPU with 4 cores; submit from a login node, `tailq train -m hydra/launcher=slurm ...`.
# Set at least the partition: hydra.launcher.partition=<yours>; pass device=auto to use the GPU.
defaults:
  - submitit_slurm
partition: null  # null = the cluster's default partition
gpus_per_node: 1
cpus_per_task: 4
mem_gb: 16
timeout_min: 240  # minutes per job; a job past it is killed (resume=<run dir> continues it)
array_parallelism: 32  # jobs of the array running at once
