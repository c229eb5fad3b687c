# @package _global_
# Thesis Table 4.2 (LASA Bended Line): ProMP/VMP x linear/sigmoid phase, 3 seeds, 500k steps each (12 runs):
#   python -m trainers.train -m experiment=table4_2_bendedline
# One cell:   python -m trainers.train experiment=table4_2_bendedline mp=vmp phase=sigmoid seed=0
# Its table:  python -m trainers.evaluate sweep=runs/sweeps/<time>
defaults:
  - override /dataset: bendedline
  - override /phase: sigmoid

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
      phase: linear,sigmoid
      seed: 0,1,2
