# The toy scenario of tests/toy_scenario.py (found through hydra.searchpath).
defaults:
  - /_schema/env@_here_
  - _self_
name: toy
_target_: toy_scenario:BeaconEnv
num_envs: 2
max_steps: 10
options:
  n_agents: 3
