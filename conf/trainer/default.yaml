epochs: 40
batch_size: 1024
lr: 1.0e-3
weight_decay: 0.0
patience: 5  # epochs without a better validation loss before stopping (per level for QR)
seed: 0
threads: 2  # torch intra-op threads
eval_batch: 65536  # rows per forward pass when scoring validation
grad_clip: 10.0  # max gradient norm; flows' early steps can spike
