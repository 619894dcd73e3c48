defaults:
  - /_schema/logger@_here_
  - _self_
backend: csv
project: cimorl
mode: offline
