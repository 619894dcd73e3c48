# @package _global_
# The CPU study preset (docs/benchmarks.md, "Learning quality"): `cimorl-train +preset=cpu60`.
# The guided recipe measured against the scripted controller: CIMORL guided by the weight-aware
# script (algo=cimorl_guided, algo.expert.preference), actions relative to the agent's own
# position, on the paper preset's batches, at the frame budget that one hour of two cores buys.
defaults:
  - override /algo: cimorl_guided
model:
  action_reference: relative
  action_reach: 1.0
algo:
  expert:
    preference: 0.5
experiment:
  total_frames: 200000
