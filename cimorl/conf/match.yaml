# cimorl-match: policies of cimorl-train checkpoints (and the scenario's scripted controller) play
# the attacker-defender scenario against each other, rotated over the teams; the score table in
# `out` (docs/attack_defend.md).
defaults:
  - _schema/match@_here_
  - env: attack_defend  # used only when every entry is scripted (else the first checkpoint's env)
  - _self_

# one entry per team: a checkpoint.pt, or `scripted` (the scenario's scripted controller;
# `scripted:rush=0.7` sets AttackDefendHeuristic's share of rushers, options joined by `;`),
# e.g. [a/checkpoint.pt,b/checkpoint.pt,scripted]
checkpoints: ???
out: outputs/match/${now:%Y-%m-%d}/${now:%H-%M-%S}
episodes: 4          # seeded episodes per match (one batched env each)
seed: 0              # env seed of every match (the same starts for every rotation)
max_steps: null      # null: the first checkpoint's env.max_steps
team_size: null      # agents per team; null: the first checkpoint's env.options.n_agents
weights: null        # [K] preference of the policies that act from given weights; null: uniform
actions: mean        # mean: deterministic; sample: seeded draws

hydra:
  run:
    dir: ${out}
  output_subdir: null
  job:
    chdir: false
