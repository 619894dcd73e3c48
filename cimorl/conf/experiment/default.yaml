defaults:
  - /_schema/experiment@_here_
  - _self_
total_frames: 40000
eval_every: 5
eval_weights: 32
eval_episodes: 2   # initial states per weight of the evaluations during training (the curves)
# initial states per weight of the final evaluation, the initial policy's (before any update)
# and the final policy's, with the bounds measured on the same starts: the summary's numbers
final_eval_episodes: 16
eval_seed: 12345
# mean: act with each Gaussian's mean (deterministic); sample: draw actions as in training, from
# a generator seeded with eval_seed (reproducible, the training RNG untouched): docs/training.md
eval_actions: mean
weights_seed: 0  # w* (training regret and evaluation weights): the same for every training seed
kmeans_clusters: 20
checkpoint_every: 5
overwrite: false  # a directory that holds a run is refused unless resumed into
device: cpu
# sync (in this process; MultiSyncCollector with collector_workers > 1), multi, async (worker
# processes collect the next batch during the update, one update behind: docs/training.md),
# distributed
collector: sync
collector_workers: 1
progress: true
# the run's figures (front.png, objectives.png, critic_front.png, learning_curves.png, and on
# wandb at every evaluation); false skips them (sweeps, tests): metrics and checkpoint only
plots: true
# the final metric cimorl-train returns, what a sweep (hydra/sweeper=optuna) maximises:
# expected_utility_conditioned | expected_utility | hypervolume (docs/training.md)
objective: expected_utility_conditioned
# torch.compile of the update's losses (forward and backward): same results to float rounding,
# the first update pays for compiling (docs/benchmarks.md, "Training throughput")
compile: false
# torch's threads: auto (1 for minibatches below 1000 samples, else torch's default) or a count
threads: auto
# evaluations in a forked child process on a snapshot of the run, while training goes on (the
# same results; docs/training.md): auto (on for a CPU run whose threads leave a core free, where
# os.fork is safe), true, false
eval_background: auto
