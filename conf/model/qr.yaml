# Quantile regression: one 4x64 ReLU MLP per level (trained together in one batched pass).
kind: qr
hparams:
  hidden: 64
  depth: 4
  noncrossing: false  # true: one shared trunk with monotone increments, levels never cross
