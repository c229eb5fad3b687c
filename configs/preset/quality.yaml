# @package _global_
# Settings that close the gap to the reference planner on LASA Angle (docs/quality.md has the ablation behind
# each line): fast's 16 batched environments and 128 x 128 networks, plus
#   - one gradient step per transition with LayerNorm critics (as RLPD), and
#   - TorchRL's target entropy -dim(action) ("auto") instead of Table A.1's 0.25, and
#   - via-point offsets in units of the demonstrations' local covariance (env.overrides.dp_units), so that a
#     random action lands inside the demonstrations about as often at every phase; in canonical units the
#     narrow bands of Sine and of the sigmoid phase's slow end are a sliver of the action box.
# Planner data in the batches (planner_data.scenes > 0, RLPD's symmetric sampling) is left out: measured, it
# anchors the policy to the planner's few-via-point solutions (test r 1.46 +- 0.22 against 3.6 without it, 3
# seeds, 20k steps, Angle VMP ReLU), and a behaviour-cloning term on it lowers r further.
# Table A.1's learning rate, batch size, discount and target update are unchanged.
#   python -m trainers.train preset=quality            # 20k steps, ~5 min on one core of a 2-core CPU
env:
  num_envs: 16
  overrides:
    dp_units: covariance  # offset = dp_scale * L a + dp_floor * a, L the nominal covariance's Cholesky factor
    dp_scale: 3.0         # a = +-1 reaches 3 standard deviations ...
    dp_floor: 0.5         # ... plus 0.5 canonical units, so far via points stay reachable where demos barely vary
network:
  hidden_sizes: [128, 128]
  critic_layer_norm: true
optim:
  utd_ratio: 1.0
loss:
  target_entropy: auto
collector:
  total_frames: 20_000  # a multiple of env.num_envs
logger:
  interval: 1_000
checkpoint:
  interval: 5_000
eval:
  interval: 5_000
