# Multi-resource assignment (paper Sec. VII-A): K consumers, collision, connectivity.
defaults:
  - /_schema/env@_here_
  - _self_
name: resource
_target_: cimorl.envs:ResourceAssignmentEnv
num_envs: 8
max_steps: 250
options:  # ResourceAssignmentConfig fields
  n_agents: 5
  n_resources: 3
  n_consumers: 4
