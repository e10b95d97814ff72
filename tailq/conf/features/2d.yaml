# Longitudinal and lateral: actions (a_lon, a_lat); features add lanes_left, lanes_right.
name: 2d
