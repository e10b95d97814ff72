# The model's own tails.
name: none
