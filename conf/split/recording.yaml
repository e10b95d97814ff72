# Split by recording: whole recordings go to one split (needs >= 3 recordings).
by: recording
fractions: {train: 0.7, val: 0.15, test: 0.15}
seed: 0
