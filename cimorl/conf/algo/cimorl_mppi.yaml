# CIMORL-MPPI (Sec. V, Alg. 2): CIMORL + the multi-objective MPPI expert, alpha* decaying 1 -> 0.
defaults:
  - cimorl
  - /_schema/algo/cimorl_expert@_here_  # after cimorl's: a schema merges onto its base class's
  - _base/expert@expert
  - _self_
name: cimorl_mppi
algorithm: cimorl_expert
use_expert: true
expert:
  kind: mppi
