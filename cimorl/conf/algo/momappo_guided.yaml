# MOMAPPO guided by the scenario's weight-aware scripted controller: the guided recipe of
# cimorl_guided.yaml on the baseline, so that the baselines table compares the algorithms rather
# than who got the guide (docs/benchmarks.md, "Baselines with the recipe").
defaults:
  - momappo
  - /_schema/algo/momappo_expert@_here_
  - _base/expert@expert
  - _self_
name: momappo_guided
algorithm: momappo_expert
use_expert: true
expert_schedule: guide
guide_fraction: 1.0
expert:
  kind: scripted
  std: 0.1
  imitation_steps: 100  # as cimorl_guided (400 in +preset=cpu60)
  preference: 0.5
