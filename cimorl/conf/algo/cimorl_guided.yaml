# CIMORL guided by the scenario's scripted controller: the expert term first (alpha* 0 -> 1 over
# the first half of the run), then PPO alone, so that the policy starts from the script's safe,
# delivering behaviour and the weights move it from there (docs/experts.md, "Guided training").
defaults:
  - cimorl
  - /_schema/algo/cimorl_expert@_here_
  - _base/expert@expert
  - _self_
name: cimorl_guided
algorithm: cimorl_expert
use_expert: true
expert_schedule: guide
guide_fraction: 0.5
expert:
  kind: scripted
  std: 0.1
  imitation_steps: 400  # DAgger on each batch while the guide lasts (benchmarks/imitation_probe.py)
