# Split by vehicle: no (recording, vehicle) appears in two splits.
by: vehicle
