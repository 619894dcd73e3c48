# wandb runs offline unless you are logged in (then set logger.mode=online); the other keys
# (project, entity, group, tags, name, notes, checkpoint_artifact) are in csv.yaml.
defaults:
  - csv
  - _self_
backend: wandb
