# MOMPPI (Alg. 2) plans each step's action with the checkpoint's policy, critic and archive,
# when its expected latency fits the control period (else the policy's action: a fallback).
defaults:
  - /_schema/deploy_expert@_here_
  - _base/budget@_here_
  - _self_
kind: mppi
samples: 1000      # T root samples
horizon: 10        # D imagined steps
