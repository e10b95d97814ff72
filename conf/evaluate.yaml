# tailq evaluate: score trained runs on a prepared test split (pinball, coverage, oracle ratio, CIs).
defaults:
  - paths: default
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

run: ???  # a training run dir, a list [a,b], or a sweep dir holding run dirs
dataset: null  # a prepared dataset dir to score on instead of each run's own (same features)
subset: test  # the split scored (train, val or test)
baseline: null  # a run dir or display name: differences are vs it; null: every pair of runs
tag: eval  # evaluation dir: <paths.root>/evaluate/<stamp>-<tag>-<k>
levels: [0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999]  # pinball + coverage levels
intervals:  # central intervals: coverage and width from these quantile pairs
  98%: [0.01, 0.99]
  90%: [0.05, 0.95]
  50%: [0.25, 0.75]
crps_grid: 99  # midpoint levels of the CRPS estimate; 0 disables it
bootstrap:
  n: 200  # resamples of vehicles (recording_id, vehicle_id); 0 disables the CIs
  ci: 0.95  # percentile interval level
  seed: 0
  method: multinomial  # or poisson (independent Poisson(1) vehicle weights)
batch_rows: 32768  # test rows per model call: bounds memory
device: cpu
figures: true
progress: true  # rich progress bar over rows (stderr)
