# cimorl-eval: evaluate a cimorl-train checkpoint (metrics.json and plots in `out`).
defaults:
  - eval_schema
  - _self_

checkpoint: ???      # path of a checkpoint.pt written by cimorl-train
out: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
eval_weights: null   # the first N of w*; null: the run's experiment.eval_weights
seed: null           # env seed of the evaluation; null: the run's experiment.eval_seed
device: null         # null: the run's experiment.device
ref_point: null      # [K] hypervolume reference, normalised units; null: the run's (0: the random policy)

hydra:
  run:
    dir: ${out}
  job:
    chdir: false     # a relative checkpoint path is read from where cimorl-eval was started
