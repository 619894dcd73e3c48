# The default networks with the policy's mean relative to the agent's own position (reach 1.0):
# the untrained policy holds its place instead of sending every agent to one point, and the
# guide's moves are within reach (docs/benchmarks.md, "Levers tried against the scripted
# controller"). Used by +preset=guided and +preset=cpu60; model=default is the paper's form.
defaults:
  - default
  - _self_
action_reference: relative
action_reach: 1.0
