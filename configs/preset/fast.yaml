# @package _global_
# Settings tuned for wall-clock time on a laptop CPU (benchmarks/bench_train.py, README): many batched envs
# share one policy call and one MP conditioning per step, fewer and cheaper gradient steps per transition.
#   python -m trainers.train preset=fast
# Table A.1's learning rate, batch size, gamma, tau and entropy settings are unchanged.
env:
  num_envs: 16
network:
  hidden_sizes: [64, 64]
optim:
  utd_ratio: 0.25
