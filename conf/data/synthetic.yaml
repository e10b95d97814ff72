# The embedded default: known-truth recordings generated into the cache, then prepared.
defaults:
  - filters@_here_: default
  - _self_

kind: synthetic
recordings: 4  # number of generated recordings
duration: 300  # s per recording
seed: 0  # generator seed; the generated files are cached by (recordings, duration, seed)
