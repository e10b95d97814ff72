# Split by vehicle: no (recording, vehicle) appears in two splits.
by: vehicle
fractions: {train: 0.7, val: 0.15, test: 0.15}
seed: 0
