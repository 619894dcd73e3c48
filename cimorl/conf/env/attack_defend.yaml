# Multi-team attacker-defender (paper Sec. VII-B): one attack objective per opponent, defence.
defaults:
  - /_schema/env@_here_
  - _self_
name: attack_defend
_target_: cimorl.envs:AttackDefendEnv
num_envs: 8
max_steps: 250
options:  # AttackDefendConfig fields
  n_teams: 4
  n_agents: 5
  # the last scripted_teams teams are played by the scripted controller (AttackDefendHeuristic,
  # its arguments overridden by script, e.g. {rush: 0.8}): train against fixed opponents
  scripted_teams: 0
  script: null
  # every episode turns the teams round the circle of homes by a random number of seats (the
  # cyclic order kept): a team trained in one seat meets every seat a rotated match gives it
  random_seats: false
