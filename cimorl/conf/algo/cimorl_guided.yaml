# CIMORL guided by the scenario's scripted controller: the expert term fades as PPO takes over
# (alpha* 0 -> 1 over algo.guide_fraction of the run) and DAgger steps on each batch fit the
# policy to the script on its own states, so that it starts from the script's safe, delivering
# behaviour and the weights move it from there (docs/experts.md, "Guided training"). The script
# is weight-aware (expert.preference 0.5), so the guide is a front, not one point. With
# model=relative (actions relative to the agent, reach 1.0) and 30k frames: +preset=guided.
defaults:
  - cimorl
  - /_schema/algo/cimorl_expert@_here_
  - _base/expert@expert
  - _self_
name: cimorl_guided
algorithm: cimorl_expert
use_expert: true
expert_schedule: guide
guide_fraction: 1.0  # the imitation fades over the whole run (0.5: PPO alone undid it, docs/benchmarks.md)
expert:
  kind: scripted
  std: 0.1
  imitation_steps: 100  # DAgger on each batch while the guide lasts (400 in +preset=cpu60)
  preference: 0.5  # the weights bend the script's choice of consumer (0: the weight-blind reference)
