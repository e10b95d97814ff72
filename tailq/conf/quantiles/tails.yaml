# Only the tails, for quick tail studies.
name: tails
levels: [0.001, 0.01, 0.99, 0.999]
