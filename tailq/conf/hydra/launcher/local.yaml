# Sweep jobs in parallel on this machine: one process per core (pip install 'tailq[parallel]').
# Each job keeps trainer.threads=1, so n_jobs jobs use n_jobs cores; set hydra.launcher.n_jobs=K.
defaults:
  - joblib
n_jobs: -1  # all cores
