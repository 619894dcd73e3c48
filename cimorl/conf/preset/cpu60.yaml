# @package _global_
# The CPU study preset (docs/benchmarks.md, "Learning quality"): `cimorl-train +preset=cpu60`,
# the guided recipe (preset/guided.yaml, repeated here: a preset is one file) at the frame budget
# that about an hour of one core of the 2-core machines buys, with the 400 DAgger steps per batch
# it was measured with (the README's budget uses 100).
defaults:
  - override /algo: cimorl_guided
  - override /model: relative
algo:
  expert:
    imitation_steps: 400
experiment:
  total_frames: 100000
