# The policy flies alone (cimorl-deploy's default).
defaults:
  - /_schema/deploy_expert@_here_
  - _base/budget@_here_
  - _self_
kind: none
samples: 0
horizon: 0
