# Diagonal Gaussian policy: MLP -> mean and log-std per action dim, Gaussian NLL.
kind: dgp
hparams:
  hidden: 64
  depth: 4
