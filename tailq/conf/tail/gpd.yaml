# Generalized Pareto tails beyond the model's 0.01 and 0.99 quantiles, fitted to the validation
# split's exceedances with a scale proportional to the state's spread q_0.99 - q_0.5 (and
# q_0.5 - q_0.01 below): evaluate scores the run both as trained and as "<name>+GPD".
name: gpd
