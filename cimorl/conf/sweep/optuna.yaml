# @package _global_
# An example hyperparameter search with Hydra's Optuna sweeper (pip install -e ".[optuna]"):
#   cimorl-train --multirun +sweep=optuna
#   cimorl-train --multirun +sweep=optuna hydra.sweeper.n_trials=50 experiment.total_frames=200000
# Every trial is one training run (a job directory of the sweep, a wandb run of its group); the
# value maximised is what cimorl-train returns, the final experiment.objective (by default the
# conditioned policy's expected utility). Add or replace search dimensions on the command line:
#   'hydra.sweeper.params.algo.gamma=choice(0.95,0.99)'
defaults:
  - override /hydra/sweeper: optuna

hydra:
  sweeper:
    direction: maximize
    study_name: cimorl
    storage: null  # e.g. sqlite:///cimorl.db to keep the study and continue it later
    n_trials: 20
    n_jobs: 1  # trials per batch handed to the launcher (parallel with a parallel launcher)
    sampler:
      seed: 0  # Optuna's TPE sampler, seeded: the same trials every time
    params:
      algo.lr: tag(log, interval(2.0e-4, 5.0e-3))
      algo.entropy_coeff: interval(0.0, 0.05)
      algo.clip_epsilon: choice(0.1, 0.2, 0.3)
