# cimorl-train: a short CIMORL run on the resource scenario by default.
defaults:
  - _schema/train@_here_
  - env: resource
  - algo: cimorl
  - model: default
  - logger: csv
  - experiment: default
  - override hydra/job_logging: cimorl  # the log file opens at the first record
  - _self_

seed: 0

hydra:
  run:
    # microseconds: two runs started in the same second get their own directories
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}_${algo.name}_${env.name}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}_${algo.name}_seed${seed}
  job:
    chdir: false  # outputs go to the run dir explicitly; relative paths stay relative to where you ran
  # Hydra writes nothing before the run has checked its config and its directory (a refused run
  # leaves a finished run's files untouched); the run writes config.yaml itself
  output_subdir: null
  help:
    app_name: cimorl-train
    header: |-
      cimorl-train: train a multi-objective multi-agent policy (docs/training.md).
      Examples: cimorl-train algo=momappo env=attack_defend seed=3
                cimorl-train +preset=throughput experiment.total_frames=300000
                cimorl-train experiment.resume=outputs/.../checkpoint.pt
                cimorl-train --multirun seed=0,1,2 logger=wandb logger.tags=[baseline]
                cimorl-train --multirun +sweep=optuna hydra.sweeper.n_trials=20
    footer: |-
      Every key of a group is checked against its schema: an unknown key or a value of the wrong
      type stops before anything runs. Hydra's own options: cimorl-train --hydra-help
    template: |-
      ${hydra.help.header}

      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      ${cimorl_groups:}

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
