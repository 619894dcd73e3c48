# @package _global_
# The guided recipe at the README's budget: `cimorl-train +preset=guided`. CIMORL guided by the
# weight-aware scripted controller (algo=cimorl_guided with algo.expert.preference), actions
# relative to the agent's own position (docs/experts.md, "Guided training"; measured in
# docs/benchmarks.md, "Levers tried against the scripted controller").
defaults:
  - override /algo: cimorl_guided
model:
  action_reference: relative
  action_reach: 1.0
