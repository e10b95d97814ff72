# @package _global_
# Where runs, prepared datasets and caches go; every primary config includes this.
paths:
  root: outputs  # runs go to <root>/<subcommand>/<stamp>-<tag>-<k>; sweeps to <root>/sweeps/<stamp>
  prepared: ${paths.root}/prepared  # prepared datasets, one directory per content fingerprint
  cache: ${paths.root}/cache  # generated known-truth recordings
hydra:
  help:
    app_name: tailq
  run:
    dir: .
  sweep:
    dir: ${paths.root}/sweeps/${now:%Y%m%d-%H%M%S}
    subdir: .
  output_subdir: null
  job:
    chdir: false
