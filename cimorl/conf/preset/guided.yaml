# @package _global_
# The README's main job: `cimorl-train +preset=guided`, the recipe that learns within its budget.
# CIMORL guided by the weight-aware scripted controller (algo=cimorl_guided: 100 DAgger steps per
# batch while the guide fades), actions relative to the agent's own position with reach 1.0
# (model=relative), 30k frames: about the plain default's wall time (docs/experts.md, "Guided
# training"; measured in docs/benchmarks.md, "The README job").
defaults:
  - override /algo: cimorl_guided
  - override /model: relative
experiment:
  total_frames: 30000
