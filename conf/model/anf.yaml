# Autoregressive normalizing flow: Gaussian base, NLL; transformer from the coupling group.
kind: anf
hparams:
  transformer: ${coupling.name}
  n_transforms: 4
  hidden: 64
  depth: 4
