# Split by recording: whole recordings go to one split (needs >= 3 recordings).
by: recording
