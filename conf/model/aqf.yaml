# Autoregressive quantile flow: uniform base, pinball loss integrated over alpha by Monte Carlo.
kind: aqf
hparams:
  transformer: ${coupling.name}
  n_transforms: 4
  hidden: 64
  depth: 4
  n_alpha: 8  # alphas drawn per sample for the Monte Carlo integral
