# tailq train: fit one quantile model on a prepared dataset; every run in a new directory.
defaults:
  - schema/train@_here_
  - paths: default
  - data: synthetic
  - features: 1d
  - split: vehicle
  - balance: none
  - model: qr
  - coupling: nlsq
  - quantiles: paper
  - trainer: default
  - _self_
