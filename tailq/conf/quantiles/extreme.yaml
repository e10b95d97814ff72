# Levels beyond the paper's, for safety analysis: 1e-5 ... 0.99999. A pinball loss at 1e-5 on
# 100 k test rows sees about one exceedance, so judge these by the quantile error to the oracle
# (known-truth data), which `tailq evaluate` reports at every level.
name: extreme
levels: [0.00001, 0.0001, 0.001, 0.999, 0.9999, 0.99999]
