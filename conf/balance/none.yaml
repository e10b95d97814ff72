# No rebalancing: the training split keeps the data's own state frequencies.
method: none
