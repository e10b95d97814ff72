# tailq prepare: recordings -> validated, versioned state->action dataset (parquet + manifest).
defaults:
  - schema/prepare@_here_
  - paths: default
  - data: synthetic
  - features: 1d
  - split: vehicle
  - balance: none
  - _self_
