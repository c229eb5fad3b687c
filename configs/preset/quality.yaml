# @package _global_
# Settings that close part of the gap to the reference planner (docs/quality.md has the ablation behind each
# line): fast's batched environments and 128 x 128 networks, plus
#   - planner episodes in every batch (RLPD's symmetric sampling), without behaviour cloning on them (measured:
#     a BC term of weight 1 lowers the test r by ~0.6 at 20k steps; squared-error cloning averages between
#     the planner's alternative routes around the obstacle, the likely reason),
#   - one gradient step per transition with LayerNorm critics (RLPD), and
#   - TorchRL's target entropy -dim(action) ("auto") instead of Table A.1's 0.25.
# Table A.1's learning rate, batch size, discount and target update are unchanged.
#   python -m trainers.train preset=quality            # 20k steps, ~8 min on one core of a 2-core CPU
env:
  num_envs: 16
network:
  hidden_sizes: [128, 128]
  critic_layer_norm: true
optim:
  utd_ratio: 1.0
loss:
  target_entropy: auto
planner_data:
  scenes: 1_000
  ratio: 0.5
  bc_weight: 0.0
collector:
  total_frames: 20_000  # a multiple of env.num_envs
logger:
  interval: 1_000
checkpoint:
  interval: 5_000
eval:
  interval: 5_000
