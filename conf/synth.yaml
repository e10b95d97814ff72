# tailq synth: write known-truth recordings in the exact highD CSV format.
defaults:
  - paths: default
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

out: ???  # directory to write NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv into
recordings: 2  # number of recordings
duration: 120  # s per recording
seed: 0
params: {}  # generator overrides, e.g. +params.road_length=100 (see docs/synthetic.md)
