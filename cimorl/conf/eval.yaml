# cimorl-eval: evaluate a cimorl-train checkpoint, or a scenario's scripted controller
# (policy=scripted env=...): metrics.json and plots in `out` (docs/evaluation.md).
defaults:
  - _schema/eval@_here_
  - env: resource    # policy=scripted only (a checkpoint brings its own env)
  - _self_

policy: checkpoint   # checkpoint | scripted (the scenario's scripted controller, no checkpoint)
checkpoint: null     # path of a checkpoint.pt written by cimorl-train (policy=checkpoint)
script: null         # policy=scripted: controller arguments to override, e.g. script={preference: 0.5} (resource: a weight-aware script)
env_options: null    # a checkpoint: scenario options over its run's, e.g. env_options={keep_range: 0.9} (the link guard); policy=scripted sets env.options.* instead
out: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
# null below: a checkpoint's run settings; with policy=scripted, cimorl-train's defaults
eval_weights: null   # the first N of w*; null: the run's experiment.eval_weights
episodes: null       # starts per weight; null: the run's experiment.final_eval_episodes
seed: null           # env seed of the evaluation; null: the run's experiment.eval_seed
weights_seed: null   # policy=scripted: the seed of w*; null: cimorl-train's experiment.weights_seed
actions: null        # mean | sample (seeded draws); null: the run's experiment.eval_actions
device: null         # null: the run's experiment.device
ref_point: null      # [K] hypervolume reference, normalised units; null: the run's (0: the random policy)
team_sizes: null     # e.g. [5,10,20]: also run the policy with these agents per team (team_sizes.*)
plots: true          # false: metrics.json only (the figures are most of a small evaluation's time)

hydra:
  run:
    dir: ${out}
  output_subdir: null  # nothing written before the checkpoint is read
  job:
    chdir: false     # a relative checkpoint path is read from where cimorl-eval was started
