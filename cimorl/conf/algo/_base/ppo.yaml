# The PPO family's defaults (the paper's training-parameter table), shared by cimorl and momappo.
gamma: 0.99
lmbda: 0.95
frames_per_batch: 2000  # rollout buffer: 8 envs x 250 steps
minibatch_size: 200
epochs: 6
lr: 2.0e-3
lr_final_fraction: 0.1  # linear decay of the learning rate to 10 %
max_grad_norm: 0.5
clip_epsilon: 0.3
entropy_coeff: 0.02
critic_coeff: 1.0
expert_coeff: 1.0
use_expert: false  # true: every batch must carry expert_loc / expert_scale
# alpha* over the run: distil (Eq. (12), 1 -> 0) | guide (0 -> 1 over the first guide_fraction)
expert_schedule: distil
guide_fraction: 0.5
# alpha* is kept inside [alpha_min, alpha_max]: alpha_max < 1 keeps the expert's share (and the
# guide's DAgger steps) for the whole run; alpha_min > 0 keeps PPO's under distil
alpha_min: 0.0
alpha_max: 1.0
normalize_advantage: true
loss_critic_type: l2
num_eval_weights: 500  # |w*|
archive_capacity: 1024
# what enters the Pareto archive (and so the utopia): GAE value targets are grounded in rewards,
# the untrained critic's outputs can set a utopia no return reaches
archive_source: value_target
archive_points: 512  # per-agent value vectors inserted per batch, at most
# the deviation from the utopia (j_max, archive, regret, advantage scales): range divides by the
# utopia-nadir range of each objective; paper by |v*| as Eq. (8) prints it (docs/objectives.md)
deviation: range
# the smallest utopia-nadir range, as a fraction of each objective's value scale
# (r_max - r_min) / (1 - gamma): keeps noise in a barely varying objective from holding j_max
deviation_floor: 0.01
rho: 0.01
