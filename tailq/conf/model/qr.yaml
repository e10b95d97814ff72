# Quantile regression: one 4x64 ReLU MLP per level (trained together in one batched pass);
# model.hparams.noncrossing=true: one shared trunk with monotone increments, levels never cross.
defaults:
  - /schema/model/qr@_here_
  - _self_
