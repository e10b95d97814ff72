# No calibration: every training vehicle trains.
name: none
