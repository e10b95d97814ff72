# Sample extraction shared by every data source.
classes: [Car, Truck]  # vehicle classes of the modeled follower
min_follow_s: 2.0  # s; keep following episodes (same leader, same lane) at least this long
thw_min: 0.0  # s; keep rows with thw in [thw_min, thw_max]
thw_max: 10.0  # s
lane_change_margin_s: 1.0  # s; drop rows within this window around a laneId change
stride: 5  # frames; 25 Hz rows are near-duplicate states, every 5th keeps 5 Hz
action_offset: 0  # frames; action = acceleration at frame t + action_offset (see docs/data.md)
