# Diagonal Gaussian policy: MLP -> mean and log-std per action dim, Gaussian NLL.
defaults:
  - /schema/model/dgp@_here_
  - _self_
