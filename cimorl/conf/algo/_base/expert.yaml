# The experts' shared defaults (algo.expert.*): a CPU budget. The paper's training budget
# (samples 2000, horizon 25) is GPU-sized: docs/benchmarks.md, "Experts".
samples: 16
horizon: 5
temperature: 0.1  # MPPI
branching: 4  # MONTS
c: [1.5, 0.5, 0.75]  # MONTS, the paper's c1, c2, c3
std_floor: 0.05
# p of the risk-sensitive V_max with several teams (Appendix, attacker-defender)
risk: 0.5
max_states: 65536
std: 0.1  # scripted: the expert's standard deviation
imitation_steps: 0  # expert-only minibatch steps after each update while alpha* < 1
preference: 0.0  # scripted: != 0 makes the guide weight-aware (> 0 importance, < 0 Tchebycheff)
ratio_floor: 0.001  # scripted: the smallest weight ratio the weight-aware script divides by
roles: index  # scripted, attacker-defender: who rushes (index | distance: from each agent's observation)
imitate: both  # what the expert term imitates: both (mu* and sigma*, Eq. (12)) or mean (mu* only)
