# The embedded default: known-truth recordings generated into the cache, then prepared.
defaults:
  - /schema/data/synthetic@_here_
  - _self_
