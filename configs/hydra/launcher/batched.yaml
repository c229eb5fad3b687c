# Train a sweep's jobs K at a time in one process, one vmapped gradient step for K runs (trainers/launcher.py):
#   python -m trainers.train -m experiment=table4_3_angle hydra/launcher=batched
# The jobs of a group must share networks, optimizer and loop settings; they may differ in dataset, MP, phase,
# seed and env overrides. docs/training.md says when it pays off.
_target_: hydra_plugins.hvmp_launcher.BatchedLauncher
runs_per_process: 12  # jobs trained together (the last group may be smaller); 1: one at a time, as hydra's basic launcher
processes: 1          # groups trained at the same time, each in a process of its own (with threads=auto each takes
                      # 1 / processes of the cores); 1: one group after the other, a group of several runs on all cores
