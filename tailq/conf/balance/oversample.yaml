# Oversample rare states in the training split only (val/test untouched); see docs/data.md.
defaults:
  - /schema/balance/oversample@_here_
  - _self_
