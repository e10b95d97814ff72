"""Vehicle-following samples (state features, action) from one validated highD recording."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from tailq.data.features import ACTION_SETS, FEATURE_SETS, state_features
from tailq.data.highd import Recording
from tailq.data.lanes import lanes_left_right

__all__ = ["SampleFilters", "DhwCheck", "KEY_COLUMNS", "longitudinal_kinematics",
           "recording_samples"]

KEY_COLUMNS = ("recording_id", "vehicle_id", "frame", "leader_id", "driving_direction")
DHW_TOLERANCE = 0.05  # m; highD positions carry 2 decimals, so a matching definition is within this


@dataclass(frozen=True)
class SampleFilters:
    """Which following rows become samples: the defaults of every ``data`` config option."""

    classes: tuple[str, ...] = ("Car", "Truck")
    min_follow_s: float = 2.0  # s
    thw_min: float = 0.0  # s
    thw_max: float = 10.0  # s
    lane_change_margin_s: float = 1.0  # s
    stride: int = 5  # frames
    action_offset: int = 0  # frames

    @classmethod
    def from_config(cls, cfg) -> SampleFilters:
        """Build from a ``data`` config node (extra keys are ignored)."""
        return cls(
            classes=tuple(cfg.classes), min_follow_s=float(cfg.min_follow_s),
            thw_min=float(cfg.thw_min), thw_max=float(cfg.thw_max),
            lane_change_margin_s=float(cfg.lane_change_margin_s), stride=int(cfg.stride),
            action_offset=int(cfg.action_offset),
        )


@dataclass
class DhwCheck:
    """Counts of following rows whose ``dhw`` matches each headway definition."""

    rows: int = 0
    front_to_rear: int = 0
    front_to_front: int = 0

    def add(self, other: DhwCheck) -> None:
        self.rows += other.rows
        self.front_to_rear += other.front_to_rear
        self.front_to_front += other.front_to_front

    def verdict(self) -> str:
        """``front_to_rear``, ``front_to_front`` or ``unknown`` (fewer than 95% of rows fit)."""
        if self.rows == 0:
            return "unknown"
        best = max(("front_to_rear", "front_to_front"), key=lambda k: getattr(self, k))
        return best if getattr(self, best) >= 0.95 * self.rows else "unknown"

    def as_dict(self) -> dict:
        return {"rows": self.rows, "front_to_rear_match": self.front_to_rear,
                "front_to_front_match": self.front_to_front, "tolerance_m": DHW_TOLERANCE,
                "verdict": self.verdict()}


def longitudinal_kinematics(rec: Recording) -> dict[str, np.ndarray]:
    """Per-row longitudinal/lateral quantities with signs in the direction of travel.

    Returns arrays (N,) aligned with ``rec.tracks``: ``direction``, ``v_ego``, ``v_lead``
    (m/s), ``a_lon``, ``a_lat`` (m/s^2, lateral positive to the left of travel), ``length``
    (m), ``front`` (x of the front bumper, m) and ``s`` (arc length along travel, m).
    """
    t = rec.tracks
    meta = rec.tracks_meta.set_index("id")
    direction = meta["drivingDirection"].reindex(t["id"]).to_numpy()
    sign = np.where(direction == 1, -1.0, 1.0)  # direction 1 drives toward -x
    x, length = t["x"].to_numpy(), t["width"].to_numpy()
    return {
        "direction": direction,
        "v_ego": sign * t["xVelocity"].to_numpy(),
        "v_lead": sign * t["precedingXVelocity"].to_numpy(),
        "a_lon": sign * t["xAcceleration"].to_numpy(),
        "a_lat": -sign * t["yAcceleration"].to_numpy(),  # left of travel is +y for direction 1
        "length": length,
        "front": np.where(direction == 1, x, x + length),
        "s": sign * np.where(direction == 1, x, x + length),
    }


def _row_of(t: pd.DataFrame, ids: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Row index of (id, frame) in ``t`` (sorted by id, frame); -1 where absent."""
    scale = np.int64(t["frame"].max() + 2)
    keys = t["id"].to_numpy() * scale + t["frame"].to_numpy()  # sorted: t is sorted by (id, frame)
    wanted = ids.astype(np.int64) * scale + frames.astype(np.int64)
    pos = np.searchsorted(keys, wanted).clip(0, len(keys) - 1)
    return np.where(keys[pos] == wanted, pos, -1)


def _near_lane_change(t: pd.DataFrame, margin: int) -> np.ndarray:
    """Rows within ``margin`` frames of a laneId change of the same vehicle."""
    ids, frames, lanes = t["id"].to_numpy(), t["frame"].to_numpy(), t["laneId"].to_numpy()
    change = np.flatnonzero((ids[1:] == ids[:-1]) & (lanes[1:] != lanes[:-1])) + 1
    near = np.zeros(len(t), dtype=bool)
    if len(change) == 0:
        return near
    pos = np.searchsorted(change, np.arange(len(t)))
    for neighbour in (pos - 1, pos):
        c = change[neighbour.clip(0, len(change) - 1)]
        near |= (ids[c] == ids) & (np.abs(frames[c] - frames) <= margin)
    return near


def _episode_length(t: pd.DataFrame) -> np.ndarray:
    """Rows in the same uninterrupted episode (same vehicle, leader and lane) as each row."""
    ids, lead, lane = (t[c].to_numpy() for c in ("id", "precedingId", "laneId"))
    new = np.r_[True, (ids[1:] != ids[:-1]) | (lead[1:] != lead[:-1]) | (lane[1:] != lane[:-1])]
    episode = np.cumsum(new) - 1
    return np.bincount(episode)[episode]


def recording_samples(
    rec: Recording, feature_set: str, filters: SampleFilters
) -> tuple[pd.DataFrame, DhwCheck]:
    """Following samples of one recording, and how its ``dhw`` column fits each definition.

    A row is a sample when the vehicle has a leader, is of a kept class, belongs to a following
    episode of at least ``min_follow_s``, is not near a lane change, lies on the frame stride,
    its THW is in range, and the action frame ``t + action_offset`` exists in its track.
    """
    t = rec.tracks
    kin = longitudinal_kinematics(rec)
    ids, frames, lead = t["id"].to_numpy(), t["frame"].to_numpy(), t["precedingId"].to_numpy()
    following = lead != 0

    lead_row = np.full(len(t), -1)
    lead_row[following] = _row_of(t, lead[following], frames[following])
    check = DhwCheck()
    has = np.flatnonzero(following & (lead_row >= 0))
    if len(has):
        rear_of_leader = kin["front"][lead_row[has]] - np.where(
            kin["direction"][has] == 1, -1.0, 1.0) * kin["length"][lead_row[has]]
        gap = np.abs(rear_of_leader - kin["front"][has])
        front_gap = np.abs(kin["front"][lead_row[has]] - kin["front"][has])
        dhw = t["dhw"].to_numpy()[has]
        check = DhwCheck(rows=len(has),
                         front_to_rear=int((np.abs(gap - dhw) <= DHW_TOLERANCE).sum()),
                         front_to_front=int((np.abs(front_gap - dhw) <= DHW_TOLERANCE).sum()))

    meta = rec.tracks_meta.set_index("id")
    kept_class = meta["class"].astype(str).str.lower().isin([c.lower() for c in filters.classes])
    margin = int(round(filters.lane_change_margin_s * rec.frame_rate))
    min_rows = int(np.ceil(filters.min_follow_s * rec.frame_rate))
    action_row = np.arange(len(t)) + filters.action_offset
    inside = (action_row >= 0) & (action_row < len(t))
    action_row = action_row.clip(0, len(t) - 1)
    keep = (
        following
        & kept_class.reindex(ids).to_numpy()
        & (_episode_length(t) >= min_rows)
        & ~_near_lane_change(t, margin)
        & (frames % filters.stride == 0)
        & inside & (ids[action_row] == ids)
    )
    left, right = lanes_left_right(t["laneId"].to_numpy(), kin["direction"], rec.n_upper,
                                   rec.n_lower)
    feats = state_features(t["dhw"].to_numpy()[keep], kin["v_ego"][keep], kin["v_lead"][keep],
                           left[keep], right[keep], feature_set=feature_set if feature_set == "2d"
                           else "1d")
    thw = feats[:, FEATURE_SETS[feature_set].index("thw")]
    in_range = (thw >= filters.thw_min) & (thw <= filters.thw_max)
    rows = np.flatnonzero(keep)[in_range]
    feats = feats[in_range]

    out = pd.DataFrame({
        "recording_id": np.full(len(rows), rec.id, dtype=np.int32),
        "vehicle_id": ids[rows].astype(np.int32),
        "frame": frames[rows].astype(np.int32),
        "leader_id": lead[rows].astype(np.int32),
        "driving_direction": kin["direction"][rows].astype(np.int8),
    })
    for j, name in enumerate(FEATURE_SETS[feature_set]):
        out[name] = feats[:, j]
    for name in ACTION_SETS[feature_set]:
        out[name] = kin[name][action_row[rows]]
    override = np.zeros(len(rows), dtype=bool)
    if rec.truth is not None:
        truth = rec.truth.sort_values(["id", "frame"])
        at = _row_of(truth, ids[action_row[rows]], frames[action_row[rows]])
        override = np.where(at >= 0, truth["override"].to_numpy()[at.clip(0)], False)
    out["override"] = override
    return out, check
