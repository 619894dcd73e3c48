# MOMAPPO (MOMAland baseline): MAPPO on the linear scalarisation, weights from a fixed set.
defaults:
  - /_schema/algo/momappo@_here_
  - _base/ppo@_here_
  - _self_
name: momappo
algorithm: momappo
num_policy_weights: 10
