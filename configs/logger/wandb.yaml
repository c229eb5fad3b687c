# TorchRL's WandbLogger, offline unless turned on: `WANDB_MODE=online` in the environment or
# `logger.mode=online`. Offline runs land in <run dir>/wandb/; upload them later with `wandb sync`.
backend: wandb
mode: ${oc.env:WANDB_MODE,offline}  # online | offline | disabled
project: hvmp
entity: null                        # team or user; null uses your wandb default
group: ${dataset.name}              # groups the cells of one table in the wandb UI
