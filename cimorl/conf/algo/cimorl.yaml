# CIMORL (paper, training-parameter table).
defaults:
  - /_schema/algo/cimorl@_here_
  - _base/ppo@_here_
  - _self_
name: cimorl
algorithm: cimorl
weight_mode: full
weights_coeff: 1.0
regret_coeff: 1.0
regret_kind: selection
# the policy's advantage: j_max (the paper: the worst weighted objective's) or weighted_sum
# (an ablation: every objective's, weighted; docs/objectives.md)
policy_signal: j_max
