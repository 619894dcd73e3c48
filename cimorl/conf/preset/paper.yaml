# @package _global_
# The paper's training-parameter table (the defaults): 8 envs x 250 steps = 2000 frames per
# iteration, 6 epochs of minibatches of 200. `cimorl-train +preset=paper` changes nothing; it names
# the reference the throughput preset is compared with (docs/benchmarks.md).
