# No rebalancing: the training split keeps the data's own state frequencies.
defaults:
  - /schema/balance/none@_here_
  - _self_
