# @package _global_
# The CPU study preset (docs/benchmarks.md, "Learning quality"): `cimorl-train +preset=cpu60`,
# the guided recipe (preset/guided.yaml, repeated here: a preset is one file) at the frame budget
# that about an hour of one core of the 2-core machines bought when it was set (~11 min today),
# with the 400 DAgger steps per batch it was measured with (the README's budget uses 100), and
# the guide's share kept at 0.5 for the second half of the run (alpha_max: on seeds 0-4 every
# seed's EU over the front above the script's, conditioned EU 0.0273 +- 0.0003 against
# 0.0239 +- 0.0062 without; docs/benchmarks.md, "Keeping the guide's share"). For the largest
# front add algo.expert.preference=0.25 algo.expert.ratio_floor=0.25: HV 2.80e-3 on seeds 0-4
# (2.1x the script's), but a broken link at one evaluation weight on two seeds ("A floor under
# the guide's weight ratio"); +env.options.keep_range=0.9 (a link guard in the vehicles) holds
# the links on four seeds of five at HV 2.52e-3 ("A guard on the last link").
defaults:
  - override /algo: cimorl_guided
  - override /model: relative
algo:
  alpha_max: 0.5
  expert:
    imitation_steps: 400
experiment:
  total_frames: 100000
