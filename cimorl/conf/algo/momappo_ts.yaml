# MOMAPPO-TS (the paper's baseline, Sec. VII): MOMAPPO + the tree search expert's loss.
defaults:
  - momappo
  - /_schema/algo/momappo_expert@_here_
  - _base/expert@expert
  - _self_
name: momappo_ts
algorithm: momappo_expert
use_expert: true
expert:
  kind: monts
