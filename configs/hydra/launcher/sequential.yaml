# The default launcher of sweeps (-m): hydra's basic launcher (one job after the other in this process; a job
# that fails is reported once all have run), except that every job is first composed and checked, and its config
# written to its run directory, before the first one trains. A bad override then fails at once, and
# `resume=<sweep dir>` finds every cell of a stopped sweep, the ones that never started included (the basic
# launcher creates a cell's directory only when it starts). hydra/launcher=basic is hydra's own;
# hydra/launcher=batched trains K jobs at a time in one process.
_target_: hydra_plugins.hvmp_launcher.SequentialLauncher
