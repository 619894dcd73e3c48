defaults:
  - /_schema/model@_here_
  - _self_
features: 32
hidden: [32, 32]
normalisation: minmax
# the scenario encoders: deepsets (the paper's Appendix DeepSets, [32, 32] MLPs per set and per
# objective) or lean (one Linear + tanh per set element and per objective: 15-23x fewer FLOPs,
# ~3x less time per sample; docs/architecture.md, docs/benchmarks.md "Encoders")
encoder: deepsets
# keyword arguments of the scenario's encoder class, e.g. {intruders: true}: the attacker-defender
# encoder's defence set also sees each opponent's offset from the own home (a departure from the
# Appendix; docs/attack_defend.md, "What the defence sees")
encoder_options: null  # null: none
share_parameters: true
# how the actor and the critic take their weights: concat appends w to the objective features; scale also
# multiplies objective k's features by K w_k (modules/policy.py). With concat the 300k-frame
# quality run learnt a policy that ignored its weight (spread 0 across the evaluation weights);
# with scale the weights move the returns (docs/benchmarks.md, "Learning quality")
conditioning: scale
# OpinionDynamicsWeights options: one RK4 substep of dt 0.25 per env step (4 vector-field
# evaluations, so 4 neighbour exchanges per step) instead of the module's 4 substeps (16): the
# update is ~2x faster and the ODE still converges within a few env steps (docs/weights.md)
weights:
  substeps: 1
# the policy's mean: absolute (a point of the arena box, the paper) or relative (the agent's own
# position plus an offset of half-width action_reach: the untrained policy holds its place)
action_reference: absolute
action_reach: 0.5
init_scale: 0.5  # the policy's standard deviation at initialisation
