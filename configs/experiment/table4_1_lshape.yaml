# @package _global_
# Thesis Table 4.1 (l-shape): ProMP/VMP x linear/relu phase, 3 seeds, 500k steps each (12 runs):
#   python -m trainers.train -m experiment=table4_1_lshape
# One cell:   python -m trainers.train experiment=table4_1_lshape mp=vmp phase=relu seed=0
# Its table:  python -m trainers.evaluate sweep=runs/sweeps/<time>
defaults:
  - override /dataset: lshape
  - override /phase: relu

collector:
  total_frames: 500_000  # Table A.1
logger:
  interval: 1_000
checkpoint:
  interval: 50_000
eval:
  interval: 10_000

hydra:
  sweeper:
    params:
      mp: promp,vmp
      phase: linear,relu
      seed: 0,1,2
