# The documented way to run a sweep on a SLURM cluster (hydra-submitit-launcher), one job per cell:
#   python -m trainers.train -m hydra/launcher=cluster experiment=table4_3_angle \
#       hydra.launcher.partition=<partition> hydra.launcher.account=<account>
# A cell that hits the time limit is not continued by itself: a relaunch into its directory is refused (it
# holds a checkpoint), so max_num_timeout stays 0. Continue killed cells with `resume=<sweep dir>` (on the
# login node, one after the other) or `resume=<run dir>` per cell in a job of your own.
defaults:
  - submitit_slurm

timeout_min: 720       # one 500k-step cell takes a few hours on one CPU core pair
cpus_per_task: 2
gpus_per_node: 0
mem_gb: 8
tasks_per_node: 1
nodes: 1
partition: null
account: null
array_parallelism: 64  # cells running at the same time
max_num_timeout: 0
