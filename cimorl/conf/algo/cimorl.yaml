# CIMORL (paper, training-parameter table).
defaults:
  - /_schema/algo/cimorl@_here_
  - _base/ppo@_here_
  - _self_
name: cimorl
algorithm: cimorl
weight_mode: full
weights_coeff: 1.0
regret_coeff: 1.0
regret_kind: selection
# the policy's advantage: weighted_sum (every objective's range-scaled advantage, weighted by the
# agent's weights) or j_max (the paper, Sec. V: the worst weighted objective's only). With j_max
# CIMORL learnt no front (quality runs, two seeds: EU -0.38 / -0.73, collision -3.0 / -4.3);
# with weighted_sum it learnt deliveries and collision (EU +0.026 / +0.022, collision +0.8 / +0.1;
# docs/benchmarks.md, "Learning quality"). algo.policy_signal=j_max gives the paper's form.
# utility: the direction of the evaluated utility itself, Eq. (3) from the nadir, which reads a
# weight the other way (a small w_k makes k the binding objective; docs/objectives.md).
policy_signal: weighted_sum
# weighted_sum's weights mixed toward uniform, (1 - l) w + l / K: every objective keeps l / K of
# the signal at every weight (the policy still acts from w); 0: off
signal_mix: 0.0
signal_floor: 0.0  # weighted_sum's weights floored, max(w, f): an objective keeps f of the signal
signal_objectives: null  # what signal_mix and signal_floor apply to (names or indices); null: all
# the human-preference prior (Sec. IV-B, Remark): pulls the Dirichlet mean toward a preference,
# [K] for every agent, [N][K] per agent or {team_0: [K], ...} per team; off while the coeff is 0
preference: null
preference_coeff: 0.0
# spectral-norm regularisation of the policy's layers (Sec. VI's stability certificate): 0 = off
spectral_coeff: 0.0
