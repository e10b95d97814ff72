# Affine transformer: z -> mu + softplus(s) z.
name: affine
