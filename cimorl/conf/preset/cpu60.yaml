# @package _global_
# The CPU study preset (docs/benchmarks.md, "Learning quality"): `cimorl-train +preset=cpu60`,
# the guided recipe (preset/guided.yaml, repeated here: a preset is one file) at the frame budget
# that about an hour of one core of the 2-core machines buys.
defaults:
  - override /algo: cimorl_guided
model:
  action_reference: relative
  action_reach: 1.0
experiment:
  total_frames: 100000
