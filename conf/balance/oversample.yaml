# Oversample rare states in the training split only (val/test untouched); see docs/data.md.
method: oversample
features: [thw, ttc_inv]  # rarity is measured on the joint histogram of these features
bins: 10  # quantile bins per feature
max_weight: 10.0  # cap on how many times a row may be repeated
seed: 0
