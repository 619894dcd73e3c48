# @package _global_
# More frames per update and fewer, larger minibatches: `cimorl-train +preset=throughput`.
# 32 envs x 250 steps = 8000 frames per iteration, 3 epochs of minibatches of 2000: 12 gradient
# steps per iteration against the paper preset's 60, i.e. 20x fewer per frame. Frames per second
# and learning quality against the paper preset: docs/benchmarks.md, "Training throughput".
env:
  num_envs: 32
algo:
  frames_per_batch: 8000
  minibatch_size: 2000
  epochs: 3
