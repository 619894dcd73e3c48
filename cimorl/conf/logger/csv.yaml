# The CSV logger (TorchRL's CSVLogger under <run>/logs/). The wandb keys live here too so that
# logger=wandb is this file with another backend; the CSV logger ignores them.
defaults:
  - /_schema/logger@_here_
  - _self_
backend: csv
project: cimorl
mode: offline  # wandb: offline | online (when logged in) | disabled
entity: null  # wandb team or user; null: your default entity
group: null  # null: a multirun's sweep directory, else none
tags: []
name: null  # null: a multirun job's overrides (hydra.job.override_dirname), else <algo>_<env>_seed<s>
notes: null
checkpoint_artifact: false  # upload checkpoint.pt as a wandb artifact at the end of the run
