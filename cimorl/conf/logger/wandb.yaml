# wandb runs offline unless you are logged in (then set mode=online).
defaults:
  - /_schema/logger@_here_
  - _self_
backend: wandb
project: cimorl
mode: offline
