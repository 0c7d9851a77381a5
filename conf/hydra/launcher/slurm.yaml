# SLURM through submitit: one job per run. Set partition/account for your cluster, e.g.
# python -m marl_sp.train -m experiment=paper hydra/launcher=slurm hydra.launcher.partition=gpu device=cuda
defaults:
  - submitit_slurm
timeout_min: 4320
cpus_per_task: 8
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 32
nodes: 1
partition: null
array_parallelism: 64
# A job at its time limit checkpoints and is requeued (up to this many times), resuming in its run dir;
# preempted jobs are requeued regardless.
max_num_timeout: 3
