defaults:
  - experiment_schema
  - _self_
total_frames: 40000
eval_every: 5
eval_weights: 32
eval_episodes: 2
eval_seed: 12345
weights_seed: 0  # w* (training regret and evaluation weights): the same for every training seed
kmeans_clusters: 20
checkpoint_every: 5
device: cpu
collector: sync
collector_workers: 1
progress: true
