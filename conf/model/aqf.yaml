# Autoregressive quantile flow: uniform base, pinball loss integrated over alpha by Monte Carlo.
kind: aqf
hparams:
  transformer: ${coupling.name}
  n_transforms: 4
  hidden: 64
  depth: 4
  n_alpha: 16  # alphas per sample; 16 reached 1.016 of the oracle at 0.001, 8 reached 1.027
  alpha_sampling: logit  # uniform | stratified | tail | logit; logit measured best in the tails
