# Any PettingZoo ParallelEnv with vector rewards (MOMAland's reward_space API), by import path.
defaults:
  - /_schema/env@_here_
  - _self_
name: pettingzoo
_target_: cimorl.envs:make_pettingzoo_env
num_envs: 1  # copies of the (unbatched) PettingZoo env, stacked by a SerialEnv
max_steps: 250
options:
  import_path: cimorl.envs:ResourceAssignmentParallelEnv
  kwargs: {}
