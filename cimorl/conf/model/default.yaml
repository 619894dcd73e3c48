defaults:
  - model_schema
  - _self_
features: 32
hidden: [32, 32]
normalisation: minmax
share_parameters: true
# OpinionDynamicsWeights options: one RK4 substep of dt 0.25 per env step (4 vector-field
# evaluations, so 4 neighbour exchanges per step) instead of the module's 4 substeps (16): the
# update is ~2x faster and the ODE still converges within a few env steps (docs/weights.md)
weights:
  substeps: 1
