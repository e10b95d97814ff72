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
  - tail: none  # tail=gpd: generalized Pareto tails beyond tail.lower / tail.upper
  - calibrate: none  # calibrate=conformal: conformal shifts from a calibration split
  - method: null  # a named method (model + coupling + hparams), e.g. method=aqf-spline
  - experiment: null  # a sweep preset: tailq train -m experiment=table1
  - _self_
