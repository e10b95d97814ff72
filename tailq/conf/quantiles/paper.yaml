# The paper's nine levels (0.001 ... 0.999).
name: paper
