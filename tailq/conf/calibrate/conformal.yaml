# Split-conformal calibration: calibrate.fraction of the train split's vehicles are set aside;
# after training, each level's quantile is shifted by the finite-sample correction that makes its
# marginal coverage at least alpha (upper levels; symmetric below 0.5). Evaluate scores the run both
# as trained and as "<name>+conformal". calibrate.bins=K: per K equal-count bins of THW (Mondrian).
# calibrate.unit=vehicle: one randomly drawn row per calibration vehicle (the guarantee is over
# vehicles); calibrate.unit=row: every row (no guarantee on rows clustered by vehicle).
name: conformal
