# @package _global_
# Where runs and sweeps go (paths.root, paths.prepared, paths.cache are in every primary config).
defaults:
  # tailq prints one line per problem and writes each run's log.txt itself
  - override /hydra/job_logging: disabled
  - override /hydra/hydra_logging: disabled
hydra:
  help:
    app_name: tailq
  run:
    dir: .
  sweep:
    dir: ${paths.root}/sweeps/${now:%Y%m%d-%H%M%S-%f}
    subdir: .
  output_subdir: null
  job:
    chdir: false
  callbacks:
    sweep_summary:  # a multirun ends with one line per job and `output: <sweep dir>`
      _target_: tailq.sweep.SweepSummary
