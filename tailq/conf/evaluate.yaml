# tailq evaluate: score trained runs on a prepared test split (pinball, coverage, oracle ratio, CIs).
defaults:
  - schema/evaluate@_here_
  - paths: default
  - quantiles: paper
  - _self_

levels: ${quantiles.levels}
