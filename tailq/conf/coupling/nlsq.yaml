# Non-linear squared transformer (Ziegler & Rush 2019), strictly monotone, analytic inverse.
name: nlsq
