# Autoregressive normalizing flow: Gaussian base, NLL; transformer from the coupling group.
defaults:
  - /schema/model/anf@_here_
  - _self_
hparams:
  transformer: ${coupling.name}
