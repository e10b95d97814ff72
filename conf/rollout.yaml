# tailq rollout: closed-loop follower rollouts of a trained run on test-split scenarios.
defaults:
  - paths: default
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

run: ???  # a training run directory (summary.json + model.pt); its dataset gives the scenarios
rollout:
  engine: batched  # batched (all rollouts at once) | highway_env (the reference, one at a time)
  policy: model  # model (the run's quantile model) | idm (the baseline only)
  mode: both  # fixed (constant alphas) | sample (fresh alpha ~ U(0,1) per step) | both
  alphas: [0.5, 0.75, 0.95, 0.99]  # fixed levels; higher = more acceleration; QR: trained levels
  samples: 32  # sampled rollouts per scenario
  duration: 10  # s per rollout; scenarios keep the same leader and lane this long
  scenarios: 50  # drawn from the test split's leader-follower pairs (all if fewer)
  seed: 0  # scenario draw and sampled levels
  baseline_idm: true  # with policy=model, also roll out the IDM follower
  idm:  # Treiber et al. (2000) highway parameters
    a_max: 1.0  # m/s^2
    b: 1.5  # m/s^2
    time_headway: 1.5  # s
    s0: 2.0  # m
    v0: 33.3  # m/s
    delta: 4.0
  plot_scenarios: 3  # DHW/acceleration figures for the first scenarios
  tag: null  # run directory tag; null = <model>-<policy>-<mode>
progress: true  # rich progress bar on stderr
