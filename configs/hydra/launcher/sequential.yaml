# The default launcher of sweeps (-m): one job after the other in this process, as hydra's basic launcher,
# except that every job is composed and checked, and its config written to its run directory, before the first
# one trains. A bad override then fails at once, and `resume=<sweep dir>` finds every cell of a killed sweep,
# the ones that never started included (the basic launcher creates a cell's directory only when it starts).
# hydra/launcher=basic is hydra's own; hydra/launcher=batched trains K jobs at a time in one process.
_target_: hydra_plugins.hvmp_launcher.BatchedLauncher
runs_per_process: 1
processes: 1
