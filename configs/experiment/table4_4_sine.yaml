# @package _global_
# Thesis Table 4.4 (LASA Sine): ProMP/VMP x linear/exp phase, 3 seeds, 500k steps each (12 runs):
#   python -m trainers.train -m experiment=table4_4_sine
# One cell:   python -m trainers.train experiment=table4_4_sine mp=vmp phase=exp seed=0
# Its table:  python -m trainers.evaluate sweep=runs/sweeps/<time>
defaults:
  - override /dataset: sine
  - override /phase: exp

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
      phase: linear,exp
      seed: 0,1,2
