# The documented way to run a sweep on a SLURM cluster (hydra-submitit-launcher), one job per cell:
#   python -m trainers.train -m hydra/launcher=cluster experiment=table4_3_angle \
#       hydra.launcher.partition=<partition> hydra.launcher.account=<account>
# Cells that hit the time limit are requeued up to max_num_timeout times; each requeued job resumes from its
# run directory's checkpoint, so set `resume` per cell if you resubmit by hand.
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
