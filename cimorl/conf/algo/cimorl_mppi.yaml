# CIMORL-MPPI (Sec. V, Alg. 2): CIMORL + the multi-objective MPPI expert, alpha* decaying 1 -> 0.
defaults:
  - cimorl
  - /_schema/algo/cimorl_mppi@_here_  # after cimorl's: a schema merges onto its base class's
  - _self_
name: cimorl_mppi
algorithm: cimorl_mppi
use_expert: true
expert:
  # a CPU budget: 16 samples x 5 steps per frame keeps an iteration of 2000 frames around a
  # minute on two cores; the paper's training budget (2000 x 25) is GPU-sized
  samples: 16
  horizon: 5
  temperature: 0.1
  std_floor: 0.05
  max_states: 65536
