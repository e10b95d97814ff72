# tailq train: fit one quantile model on a prepared dataset; every run in a new directory.
defaults:
  - paths: default
  - data: synthetic
  - features: 1d
  - split: vehicle
  - balance: none
  - model: qr
  - coupling: nlsq
  - quantiles: paper
  - trainer: default
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

dataset: null  # a prepared dataset dir; null = prepare from data/features/split/balance on demand
resume: null  # a run dir: continue its last checkpoint in place
progress: true
