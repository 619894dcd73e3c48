# CIMORL-TS (Sec. V, Alg. 1): CIMORL + the multi-objective neural tree search expert.
defaults:
  - cimorl
  - /_schema/algo/cimorl_expert@_here_
  - _base/expert@expert
  - _self_
name: cimorl_ts
algorithm: cimorl_expert
use_expert: true
expert:
  kind: monts
