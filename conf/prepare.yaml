# tailq prepare: recordings -> validated, versioned state->action dataset (parquet + manifest).
defaults:
  - paths: default
  - data: synthetic
  - features: 1d
  - split: vehicle
  - balance: none
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

progress: true  # rich progress bar over recordings
workers: 2  # recordings read in parallel processes; 1 = in this process
