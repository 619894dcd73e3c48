defaults:
  - model_schema
  - _self_
features: 32
hidden: [32, 32]
normalisation: minmax
share_parameters: true
weights: {}
