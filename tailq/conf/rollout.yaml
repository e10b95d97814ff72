# tailq rollout: closed-loop follower rollouts of a trained run on test-split scenarios.
defaults:
  - schema/rollout@_here_
  - paths: default
  - _self_
