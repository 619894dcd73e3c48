# CIMORL guided by the scenario's scripted controller: the expert term fades as PPO takes over
# (alpha* 0 -> 1 over algo.guide_fraction of the run) and 400 DAgger steps per batch fit the
# policy to the script on its own states, so that it starts from the script's safe, delivering
# behaviour and the weights move it from there (docs/experts.md, "Guided training"). The script
# is weight-aware (expert.preference 0.5), so the guide is a front, not one point. The measured
# recipe adds model.action_reference=relative model.action_reach=1.0: +preset=guided.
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
  imitation_steps: 400  # DAgger on each batch while the guide lasts (benchmarks/imitation_probe.py)
  preference: 0.5  # the weights bend the script's choice of consumer (0: the weight-blind reference)
