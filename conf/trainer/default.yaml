epochs: 40
batch_size: 1024
lr: 1.0e-3
lr_patience: 2  # epochs without a better validation loss before the learning rate is halved
lr_factor: 0.5
weight_decay: 0.0
patience: 5  # epochs without a better validation loss before stopping (per level for QR)
seed: 0
threads: 1  # torch intra-op threads; 4x64 MLPs are too small to gain from 2, and lose 10x under load
eval_batch: 65536  # rows per forward pass when scoring validation
grad_clip: 10.0  # max gradient norm (not for independent QR, where it would couple the levels)
