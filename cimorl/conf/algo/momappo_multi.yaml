# MOMAPPO as MOMAland and the paper run it: one policy per training weight, trained one after the
# other (the paper: 150e3 frames each, so experiment.total_frames = num_policy_weights x 150000);
# each evaluation weight picks the best policy of the set.
defaults:
  - /_schema/algo/momappo_multi@_here_
  - _base/ppo@_here_
  - _self_
name: momappo_multi
algorithm: momappo_multi
num_policy_weights: 5
