# @package _global_
# Settings tuned for wall-clock time on a CPU (benchmarks/bench_train.py): 16 batched environments share one
# policy call and one batched MP conditioning per step, 128 x 128 networks cost a fraction of 256 x 256 per
# gradient step, and half a gradient step per transition. Table A.1's learning rate, batch size, discount,
# target update and entropy settings are unchanged.
#   python -m trainers.train preset=fast            # 20k steps, about two minutes on a laptop CPU
env:
  num_envs: 16
network:
  hidden_sizes: [128, 128]
optim:
  utd_ratio: 0.5
collector:
  total_frames: 20_000  # a multiple of env.num_envs
logger:
  interval: 1_000
checkpoint:
  interval: 5_000
eval:
  interval: 5_000
