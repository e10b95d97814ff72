# Real highD (or any directory in its format): NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv.
defaults:
  - filters@_here_: default
  - _self_

kind: highd
root: ???  # directory holding the recordings
recordings: null  # list of recording ids, e.g. [1,2,3]; null = all found in root
