"""Known-truth generator: simulate highD-format recordings from the synthetic following model."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv

from tailq.data.features import V_EGO_MIN, state_features
from tailq.data.highd import RECORDING_META_COLUMNS, TRACKS_COLUMNS, TRACKS_META_COLUMNS
from tailq.data.synthetic_model import (
    DEFAULT_PARAMS,
    GENERATOR,
    Oracle,
    oracle_cdf_lat,
    oracle_cdf_lon,
    oracle_from_manifest,
    oracle_quantile_lat,
    oracle_quantile_lon,
    resolve_params,
    sample_lat,
    sample_lon,
)
from tailq.errors import TailqError

__all__ = [
    "GENERATOR",
    "VERSION",
    "FRAME_RATE",
    "DEFAULT_PARAMS",
    "SIM_DEFAULTS",
    "TRACKS_COLUMNS",
    "TRACKS_META_COLUMNS",
    "RECORDING_META_COLUMNS",
    "generate",
    "Oracle",
    "oracle_from_manifest",
    "oracle_quantile_lon",
    "oracle_quantile_lat",
    "oracle_cdf_lon",
    "oracle_cdf_lat",
    "sample_lon",
    "sample_lat",
]

VERSION = 1
FRAME_RATE = 25  # Hz
DT = 1.0 / FRAME_RATE  # s

SIM_DEFAULTS: dict[str, float] = {
    "road_length": 420.0,  # m, recorded section
    "warmup_s": 30.0,  # s simulated before frame 1 so that the section starts in steady state
    "truck_share": 0.25,  # of arrivals in the rightmost lane (a third of it one lane further left)
    "dense_share": 0.25,  # arrivals with entry THW in [0.45, 0.9] s
    "free_share": 0.10,  # arrivals with entry THW in [3, 8] s
    "lane_change_share": 0.05,  # cars with one scripted lane change
    "lane_change_s": 4.0,  # s, duration of the scripted manoeuvre
    "head_brake_rate": 0.05,  # 1/s, braking episodes of the vehicle at the front of a lane
    "lat_offset_max": 0.4,  # m from the lane centre before a flagged steering correction
    "lat_return_speed": 0.1,  # m/s toward the centre after a correction
    "gap_min": 1.0,  # m, collision-avoidance target gap
    "brake_required_max": 7.5,  # m/s^2, kinematic deceleration need that triggers an override
    "brake_max": 10.0,  # m/s^2, strongest override braking
}

_NO_LEADER_GAP = 1000.0  # m, placeholder headway of free vehicles (their features are unused)
_TTC_EQUAL_SPEEDS = 1e6  # s, finite stand-in for dhw / 0
_WEEKDAYS = ("Monday", "Tuesday", "Wednesday", "Thursday", "Friday", "Saturday", "Sunday")


@dataclass(frozen=True)
class _Layout:
    upper: np.ndarray  # m, y of the upper markings (top to bottom), 2 decimals
    lower: np.ndarray  # m

    @property
    def n_up(self) -> int:
        return len(self.upper) - 1

    @property
    def n_lo(self) -> int:
        return len(self.lower) - 1


def _layout(rng: np.random.Generator) -> _Layout:
    n_up, n_lo = (int(n) for n in rng.integers(2, 4, size=2))
    width = rng.uniform(3.6, 4.0)  # m per lane
    top = rng.uniform(7.5, 9.5)  # m
    upper = top + width * np.arange(n_up + 1)
    lower = upper[-1] + rng.uniform(3.5, 5.0) + width * np.arange(n_lo + 1)
    return _Layout(np.round(upper, 2), np.round(lower, 2))


def _lane_tables(lay: _Layout) -> dict[str, np.ndarray]:
    """Per-laneId lookups: centre y, direction, lanes to the left/right (doc formulas)."""
    n_up, n_lo = lay.n_up, lay.n_lo
    size = n_up + n_lo + 3
    lane = np.arange(size)
    centre = np.zeros(size)
    centre[2 : n_up + 2] = 0.5 * (lay.upper[:-1] + lay.upper[1:])
    centre[n_up + 3 :] = 0.5 * (lay.lower[:-1] + lay.lower[1:])
    is_up = (lane >= 2) & (lane <= n_up + 1)
    is_lo = lane >= n_up + 3
    left = np.where(is_up, n_up + 1 - lane, np.where(is_lo, lane - (n_up + 3), 0))
    right = np.where(is_up, lane - 2, np.where(is_lo, n_up + n_lo + 2 - lane, 0))
    ids = np.concatenate([lane[is_up], lane[is_lo]])
    return {"centre": centre, "left": left, "right": right, "ids": ids,
            "dir": np.where(is_up, 1, 2)}


def _draw_arrival(rng: np.random.Generator, rank: int, sim: dict[str, float]) -> dict[str, Any]:
    """Attributes of the next vehicle of a lane; ``rank`` = lanes to its right."""
    p_truck = sim["truck_share"] * (1.0 if rank == 0 else 1.0 / 3.0 if rank == 1 else 0.0)
    truck = bool(rng.random() < p_truck)
    u = rng.random()
    if u < sim["dense_share"]:
        thw = rng.uniform(0.45, 0.9)
    elif u < sim["dense_share"] + sim["free_share"]:
        thw = rng.uniform(3.0, 8.0)
    else:
        thw = float(np.clip(rng.lognormal(math.log(1.4), 0.4), 0.6, 4.0))
    if truck:
        length, width, vdes = rng.uniform(12.0, 18.0), rng.uniform(2.4, 2.6), rng.uniform(22, 25)
    else:
        length, width = rng.uniform(4.0, 5.0), rng.uniform(1.8, 2.1)
        vdes = float(np.clip(27.0 + 3.5 * rank + rng.normal(0.0, 2.5), 23.0, 42.0))
    return {
        "truck": truck, "w": round(length, 2), "h": round(width, 2), "vdes": vdes, "thw": thw,
        "dv": rng.normal(0.0, 1.5),
        "lc": bool(rng.random() < sim["lane_change_share"]) and not truck,
        "lc_at": rng.uniform(40.0, 250.0), "lc_left": bool(rng.random() < 0.5),
    }


def _simulate(
    rng: np.random.Generator, n_frames: int, lay: _Layout, q: dict[str, float],
    sim: dict[str, float],
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Run the traffic; returns per-row state (frame, (M, 9) block) and the vehicle table.

    Row columns: uid, x, y, v (m/s, travel direction), yVelocity, a_lon, yAcceleration, laneId,
    override. Row t holds the state at frame t and the action applied from t to t + 1.
    """
    road = sim["road_length"]
    lanes = _lane_tables(lay)
    marks = np.concatenate([lay.upper, lay.lower])
    lane_ids = lanes["ids"]
    n_lane = len(lane_ids)
    cap = 40 * n_lane  # more than a jammed 420 m lane holds
    alive = np.zeros(cap, bool)
    uid = np.full(cap, -1, np.int64)
    xb, yb, v, vy = (np.zeros(cap) for _ in range(4))
    w, h, vdes, travelled = np.ones(cap), np.ones(cap), np.full(cap, 30.0), np.zeros(cap)
    sgn, lsgn, front_off = np.ones(cap), np.ones(cap), np.zeros(cap)
    brake_left, brake_decel = np.zeros(cap, np.int64), np.zeros(cap)
    lc_pending, lc_left = np.zeros(cap, bool), np.zeros(cap, bool)
    lc_at, lc_amp, lc_k = np.zeros(cap), np.zeros(cap), np.full(cap, -1, np.int64)
    lc_n = int(round(sim["lane_change_s"] * FRAME_RATE))
    veh: dict[str, list] = {"w": [], "h": [], "truck": [], "dir": []}
    nxt = [_draw_arrival(rng, int(lanes["right"][lid]), sim) for lid in lane_ids]
    since = np.full(n_lane, math.inf)  # s since the lane's last arrival
    nxt_thw, nxt_dv, nxt_vdes, nxt_w = (
        np.array([nv[key] for nv in nxt], dtype=np.float64) for key in ("thw", "dv", "vdes", "w")
    )
    entry_off = np.where(lanes["dir"][lane_ids] == 1, road, 0.0)  # s of the entry edge is -this
    n_warm = int(round(sim["warmup_s"] * FRAME_RATE))
    blocks: list[np.ndarray] = []
    counts: list[int] = []
    lane_arr = lane_ids.astype(np.int64)
    gmin, dmax = sim["gap_min"], sim["brake_required_max"]

    for t in range(n_warm + n_frames):
        yc = yb + 0.5 * h
        lane = np.searchsorted(marks, yc, side="right") + 1  # laneId from the box centre
        lk = np.where(alive, lane, 999)
        s_front = sgn * xb + front_off  # m along the travel direction
        order = np.lexsort((s_front, lk))
        lks = lk[order]
        same = (lks[1:] == lks[:-1]) & (lks[1:] < 999)
        leader = np.full(cap, -1, np.int64)
        leader[order[:-1]] = np.where(same, order[1:], -1)
        has = leader >= 0
        li = np.maximum(leader, 0)
        gap = np.where(has, s_front[li] - w[li] - s_front, _NO_LEADER_GAP)  # front_to_rear
        v_lead = np.where(has, v[li], v)
        lane_c = np.minimum(lane, len(lanes["centre"]) - 1)
        feat = state_features(gap, v, v_lead, lanes["left"][lane_c], lanes["right"][lane_c], "2d")
        a_model = sample_lon(feat, rng, q)

        # free-road law of lane heads, with occasional braking episodes
        a_free = np.minimum(1.0 - (v / vdes) ** 4, 1.0) + 0.1 * rng.laplace(size=cap)
        start = alive & ~has & (brake_left == 0) & (rng.random(cap) < sim["head_brake_rate"] * DT)
        if start.any():
            k = int(start.sum())
            brake_left[start] = rng.integers(25, 76, size=k)
            brake_decel[start] = rng.uniform(1.5, 4.0, size=k)
        braking = brake_left > 0
        a_free = np.where(braking, -brake_decel, a_free)
        brake_left = np.maximum(brake_left - 1, 0)
        a = np.where(has, a_model, a_free)
        a_lat = sample_lat(feat, a, rng, q)
        override = np.zeros(cap, bool)

        # collision avoidance; the decision uses the state only, so it cannot bias the kept rows
        a_lead = a[li]
        dv = v - v_lead
        g0 = gap + (v_lead - v) * DT + 0.5 * a_lead * DT**2  # next gap if ego holds its speed
        d_req = np.where(dv > 0, dv**2 / (2.0 * np.maximum(gap - gmin, 0.1)), 0.0)
        unsafe = has & ((g0 < gmin) | (d_req > dmax))
        if unsafe.any():
            target = np.minimum(gmin, gap)
            a_need = a_lead + 2.0 * (gap - target + (v_lead - v) * DT) / DT**2
            a_safe = np.maximum(np.minimum(-1.2 * d_req, a_need), -sim["brake_max"])
            a = np.where(unsafe, a_safe, a)
            override |= unsafe
        stop = alive & (v + a * DT < 0.0)
        a = np.where(stop, -v / DT, a)
        override |= stop

        # lateral: flagged corrections keep the unmodelled lateral offset inside the lane
        vlat = lsgn * vy  # m/s, positive to the left
        off = lsgn * (yc - lanes["centre"][lane_c])  # m left of the lane centre
        in_lc = lc_k >= 0
        drift = alive & ~in_lc & (np.abs(off) > sim["lat_offset_max"]) & (off * vlat > 0)
        a_lat = np.where(drift, (-np.sign(off) * sim["lat_return_speed"] - vlat) / DT, a_lat)
        override |= drift
        if in_lc.any():
            a_lat = np.where(in_lc, lc_amp * np.sin(2.0 * math.pi * lc_k / lc_n), a_lat)
            override |= in_lc
            lc_k = np.where(in_lc, lc_k + 1, lc_k)
            lc_k[lc_k >= lc_n] = -1
        cand = np.flatnonzero(alive & lc_pending & (travelled >= lc_at) & ~in_lc)
        for i in cand.tolist():
            _try_lane_change(i, lane, lk, s_front, w, v, lanes, lc_left, lc_pending, lc_k,
                             lc_amp, lc_n, lsgn)
        ay = lsgn * a_lat  # m/s^2, image y

        if t >= n_warm:
            idx = np.flatnonzero(alive)
            blocks.append(np.stack((uid, xb, yb, v, vy, a, ay, lane, override), axis=1)[idx])
            counts.append(len(idx))

        # constant-acceleration step over one frame
        ds = v * DT + 0.5 * a * DT**2  # m
        xb += sgn * ds
        travelled += ds
        v = np.maximum(v + a * DT, 0.0)
        yb += vy * DT + 0.5 * ay * DT**2
        vy += ay * DT
        alive &= np.where(sgn > 0, xb + w <= road, xb >= 0.0)

        # arrivals at the entry edge, behind the lane's rearmost vehicle
        pos = np.minimum(np.searchsorted(lks, lane_arr), cap - 1)
        occupied = lks[pos] == lane_arr
        rear = order[pos]
        rear_s = sgn[rear] * xb[rear] + front_off[rear] - w[rear]
        rear_v = v[rear]
        since += DT
        v_new = np.where(
            occupied & (nxt_thw < 3.0),
            np.maximum(10.0, np.minimum(rear_v + nxt_dv, nxt_vdes + 3.0)), nxt_vdes,
        )
        gap_ok = ~occupied | (rear_s - (nxt_w - entry_off) >= np.maximum(nxt_thw * v_new, 5.0))
        for k in np.flatnonzero(gap_ok & (since >= nxt_thw)).tolist():
            free = np.flatnonzero(~alive)
            if len(free) == 0:
                break
            i, nv, lid = int(free[0]), nxt[k], int(lane_ids[k])
            direction = int(lanes["dir"][lid])
            alive[i], uid[i] = True, len(veh["w"])
            w[i], h[i], vdes[i], v[i], vy[i] = nv["w"], nv["h"], nv["vdes"], v_new[k], 0.0
            sgn[i], lsgn[i] = (-1.0, 1.0) if direction == 1 else (1.0, -1.0)
            front_off[i] = nv["w"] if direction == 2 else 0.0
            xb[i] = road - nv["w"] if direction == 1 else 0.0
            yb[i] = lanes["centre"][lid] - 0.5 * nv["h"]
            travelled[i], brake_left[i], lc_k[i] = 0.0, 0, -1
            lc_pending[i], lc_at[i], lc_left[i] = nv["lc"], nv["lc_at"], nv["lc_left"]
            for key in ("w", "h", "truck"):
                veh[key].append(nv[key])
            veh["dir"].append(direction)
            since[k] = 0.0
            nxt[k] = _draw_arrival(rng, int(lanes["right"][lid]), sim)
            for arr, key in ((nxt_thw, "thw"), (nxt_dv, "dv"), (nxt_vdes, "vdes"), (nxt_w, "w")):
                arr[k] = nxt[k][key]

    frames = np.repeat(np.arange(1, n_frames + 1), counts)
    rows = np.concatenate(blocks) if blocks else np.zeros((0, 9))
    return frames, rows, {k: np.asarray(val) for k, val in veh.items()}


def _try_lane_change(
    i: int, lane: np.ndarray, lk: np.ndarray, s_front: np.ndarray, w: np.ndarray, v: np.ndarray,
    lanes: dict[str, np.ndarray], lc_left: np.ndarray, lc_pending: np.ndarray, lc_k: np.ndarray,
    lc_amp: np.ndarray, lc_n: int, lsgn: np.ndarray,
) -> None:
    """Start vehicle ``i``'s scripted lane change if the target lane has room (else retry later)."""
    lid = int(lane[i])
    n_left, n_right = int(lanes["left"][lid]), int(lanes["right"][lid])
    go_left = (lc_left[i] and n_left > 0) or n_right == 0
    if (go_left and n_left == 0) or (not go_left and n_right == 0):
        lc_pending[i] = False
        return
    side = 1.0 if go_left else -1.0  # lateral sign, positive to the left
    target = lid + int(side * lsgn[i])  # left is +1 laneId in direction 1, -1 in direction 2
    others = np.flatnonzero(lk == target)
    ahead = s_front[others] - w[others] - s_front[i]  # m, their rear minus our front
    behind = s_front[i] - w[i] - s_front[others]  # m, our rear minus their front
    need_behind = 10.0 + 3.0 * np.maximum(v[others] - v[i], 0.0)
    clear = (ahead > 10.0) | ((behind > 0) & (behind > need_behind))
    if not np.all(clear & ((ahead > 10.0) | (behind > 0))):
        return
    dist = abs(lanes["centre"][target] - lanes["centre"][lid])  # m
    duration = lc_n * DT
    lc_amp[i] = side * dist * 2.0 * math.pi / duration**2  # m/s^2, one sine period moves `dist`
    lc_k[i] = 0
    lc_pending[i] = False


def _at(order: np.ndarray, g_sorted: np.ndarray, pos: np.ndarray, gq: np.ndarray) -> np.ndarray:
    """Row at sorted position ``pos`` if that position exists and lies in group ``gq``, else -1."""
    n = len(order)
    pc = np.clip(pos, 0, max(n - 1, 0))
    return np.where((pos >= 0) & (pos < n) & (g_sorted[pc] == gq), order[pc], -1)


def _tracks(
    frames: np.ndarray, rows: np.ndarray, veh: dict[str, np.ndarray], lay: _Layout, road: float
) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray]:
    """highD tracks and tracksMeta tables (ordered by id, frame) and the override column."""
    uid = rows[:, 0].astype(np.int64)
    xb, yb, v, vy, a_lon, ay = (rows[:, j] for j in range(1, 7))
    lane = rows[:, 7].astype(np.int64)
    override = rows[:, 8].astype(np.int64)
    _, inv = np.unique(uid, return_inverse=True)
    vid = inv.astype(np.int64) + 1  # spawn order is first-appearance order
    w, h, direction = veh["w"][uid], veh["h"][uid], veh["dir"][uid]
    sgn = np.where(direction == 2, 1.0, -1.0)
    s_front = sgn * xb + np.where(direction == 2, w, 0.0)  # same arithmetic as the simulator
    s_rear = s_front - w
    n = len(rows)

    order = np.lexsort((s_front, lane, frames))
    group = frames * 16 + lane
    g_sorted = group[order]
    same = g_sorted[1:] == g_sorted[:-1]
    prec = np.full(n, -1, np.int64)
    foll = np.full(n, -1, np.int64)
    prec[order[:-1]] = np.where(same, order[1:], -1)
    foll[order[1:]] = np.where(same, order[:-1], -1)
    has = prec >= 0
    pc = np.maximum(prec, 0)
    dhw = np.where(has, s_rear[pc] - s_front, 0.0)  # m, front_to_rear
    v_lead = v[pc]
    dv = v - v_lead
    thw = np.where(has, dhw / np.maximum(v, V_EGO_MIN), 0.0)
    safe_dv = np.where(dv == 0.0, 1.0, dv)
    ttc = np.where(has, np.where(dv == 0.0, _TTC_EQUAL_SPEEDS, dhw / safe_dv), 0.0)

    lanes = _lane_tables(lay)
    scale = 2048.0  # m per group in the search key, above any |s| + offset
    kf = group * scale + (s_front + 512.0)
    kr = group * scale + (s_rear + 512.0)
    kf_sorted = kf[order]
    order_r = np.argsort(kr, kind="stable")
    kr_sorted, gr_sorted = kr[order_r], group[order_r]
    ids = {}
    for name, count, step in (
        ("left", lanes["left"][lane], np.where(direction == 1, 1, -1)),
        ("right", lanes["right"][lane], np.where(direction == 1, -1, 1)),
    ):
        gq = frames * 16 + lane + step
        # preceding: first box whose rear is ahead of our front; following: last box whose front
        # is behind our rear; alongside: the box right after the following one, if it overlaps us
        p = _at(order_r, gr_sorted, np.searchsorted(kr_sorted, gq * scale + s_front + 512.0), gq)
        fpos = np.searchsorted(kf_sorted, gq * scale + s_rear + 512.0, side="right")
        f = _at(order, g_sorted, fpos - 1, gq)
        al = _at(order, g_sorted, fpos, gq)
        al = np.where((al >= 0) & (s_rear[np.maximum(al, 0)] < s_front), al, -1)
        for kind, rix in (("Preceding", p), ("Alongside", al), ("Following", f)):
            ids[name + kind + "Id"] = np.where((count > 0) & (rix >= 0), vid[np.maximum(rix, 0)], 0)

    x_vel = sgn * v
    tracks = pd.DataFrame({
        "frame": frames, "id": vid, "x": xb, "y": yb, "width": w, "height": h,
        "xVelocity": x_vel, "yVelocity": vy, "xAcceleration": sgn * a_lon, "yAcceleration": ay,
        "frontSightDistance": np.where(direction == 2, road - (xb + w), xb),
        "backSightDistance": np.where(direction == 2, xb, road - (xb + w)),
        "dhw": dhw, "thw": thw, "ttc": ttc,
        "precedingXVelocity": np.where(has, x_vel[pc], 0.0),
        "precedingId": np.where(has, vid[pc], 0),
        "followingId": np.where(foll >= 0, vid[np.maximum(foll, 0)], 0),
        **ids, "laneId": lane,
    })
    out = np.lexsort((frames, vid))
    tracks = tracks.iloc[out].reset_index(drop=True)
    meta = _tracks_meta(tracks, veh["truck"][uid][out], direction[out])
    return tracks, meta, override[out]


def _tracks_meta(tracks: pd.DataFrame, truck: np.ndarray, direction: np.ndarray) -> pd.DataFrame:
    """One tracksMeta row per id from the (id, frame)-ordered tracks and per-row class/direction."""
    vid = tracks["id"].to_numpy()
    ids, start, count = np.unique(vid, return_index=True, return_counts=True)
    last = start + count - 1
    frame = tracks["frame"].to_numpy()
    x = tracks["x"].to_numpy()
    speed = np.abs(tracks["xVelocity"].to_numpy())
    has = tracks["precedingId"].to_numpy() > 0
    ttc = tracks["ttc"].to_numpy()

    def masked_min(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        m = np.minimum.reduceat(np.where(mask, values, np.inf), start)
        return np.where(np.isfinite(m), m, -1.0)

    lane = tracks["laneId"].to_numpy()
    change = np.concatenate([[0], (np.diff(lane) != 0) & (np.diff(vid) == 0)]).astype(np.int64)
    return pd.DataFrame({
        "id": ids, "width": tracks["width"].to_numpy()[start],
        "height": tracks["height"].to_numpy()[start],
        "initialFrame": frame[start], "finalFrame": frame[last], "numFrames": count,
        "class": np.where(truck[start], "Truck", "Car"),
        "drivingDirection": direction[start],
        "traveledDistance": np.abs(x[last] - x[start]),
        "minXVelocity": np.minimum.reduceat(speed, start),
        "maxXVelocity": np.maximum.reduceat(speed, start),
        "meanXVelocity": np.add.reduceat(speed, start) / count,
        "minDHW": masked_min(tracks["dhw"].to_numpy(), has),
        "minTHW": masked_min(tracks["thw"].to_numpy(), has),
        "minTTC": masked_min(ttc, has & (ttc > 0)),
        "numLaneChanges": np.add.reduceat(change, start),
    })


def _recording_meta(
    rec_id: int, rng: np.random.Generator, lay: _Layout, meta: pd.DataFrame, n_frames: int
) -> pd.DataFrame:
    n_trucks = int((meta["class"] == "Truck").sum())
    return pd.DataFrame([{
        "id": rec_id, "frameRate": FRAME_RATE, "locationId": int(rng.integers(1, 7)),
        "speedLimit": float(rng.choice([-1.0, 27.78, 33.33, 36.11])),  # m/s, -1 = none
        "month": f"{int(rng.integers(1, 13)):02d}.2017",
        "weekDay": _WEEKDAYS[int(rng.integers(0, 5))],
        "startTime": f"{int(rng.integers(7, 18)):02d}:{int(rng.integers(0, 60)):02d}",
        "duration": n_frames / FRAME_RATE,  # s
        "totalDrivenDistance": float(meta["traveledDistance"].sum()),  # m
        "totalDrivenTime": float(meta["numFrames"].sum()) / FRAME_RATE,  # s
        "numVehicles": len(meta), "numCars": len(meta) - n_trucks, "numTrucks": n_trucks,
        "upperLaneMarkings": ";".join(f"{m:.2f}" for m in lay.upper),
        "lowerLaneMarkings": ";".join(f"{m:.2f}" for m in lay.lower),
    }])


def _fixed6(values: np.ndarray) -> pa.Array:
    """Float column as decimal128(18, 6): Arrow prints decimals from integers, several times
    faster than float formatting, and always with exactly 6 decimals."""
    micro = np.rint(np.asarray(values, dtype=np.float64) * 1e6).astype(np.int64)
    words = np.stack([micro, micro >> 63], axis=1).ravel()  # little-endian 128-bit two's complement
    return pa.Array.from_buffers(pa.decimal128(18, 6), len(micro), [None, pa.py_buffer(words)])


def _csv(df: pd.DataFrame, path: Path) -> None:
    """Write ``df`` as CSV: integers as integers, floats with 6 decimals, strings unquoted
    (no value contains a comma)."""
    cols = {
        c: _fixed6(df[c].to_numpy()) if df[c].dtype.kind == "f" else pa.array(df[c].to_numpy())
        for c in df.columns
    }
    with open(path, "wb") as f:
        f.write((",".join(df.columns) + "\n").encode())
        pa_csv.write_csv(pa.table(cols), f, pa_csv.WriteOptions(
            include_header=False, quoting_style="none"))


def _split_params(params: dict[str, Any]) -> tuple[dict[str, float], dict[str, float]]:
    model = {k: v for k, v in params.items() if k in DEFAULT_PARAMS}
    sim = dict(SIM_DEFAULTS)
    for key, value in params.items():
        if key in SIM_DEFAULTS:
            sim[key] = float(value)
        elif key not in DEFAULT_PARAMS:
            raise TailqError(f"unknown synthetic generator parameter {key!r}")
    return resolve_params(model), sim


def generate(
    out_dir: str | Path, recordings: int, duration_s: float, seed: int, **params: float
) -> list[Path]:
    """Simulate ``recordings`` highD-format recordings of ``duration_s`` seconds into ``out_dir``.

    Writes ``NN_tracks.csv``, ``NN_tracksMeta.csv``, ``NN_recordingMeta.csv`` and ``NN_truth.csv``
    per recording and one ``truth.json``; each file is built in a temporary directory and moved
    into place, so a reader never sees a partial file. Output is byte-identical for equal
    arguments.

    Args:
        out_dir: Target directory (created if needed).
        recordings: Number of recordings, 1..99.
        duration_s: Recorded seconds per recording.
        seed: Seed of ``np.random.default_rng``; recording r uses the r-th spawned stream.
        **params: Overrides of :data:`DEFAULT_PARAMS` (model) or :data:`SIM_DEFAULTS` (traffic).

    Returns:
        Paths of the written files.

    Example:
        >>> import tempfile
        >>> paths = generate(tempfile.mkdtemp(), recordings=1, duration_s=2.0, seed=0)
        >>> [p.name for p in paths]  # doctest: +NORMALIZE_WHITESPACE
        ['01_tracks.csv', '01_tracksMeta.csv', '01_recordingMeta.csv', '01_truth.csv',
         'truth.json']
    """
    if not 1 <= int(recordings) <= 99:
        raise TailqError(f"recordings must be in 1..99, got {recordings}")
    n_frames = int(round(float(duration_s) * FRAME_RATE))
    if n_frames < 1:
        raise TailqError(f"duration_s must be at least one frame (0.04 s), got {duration_s}")
    q, sim = _split_params(params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    streams = np.random.default_rng(seed).spawn(int(recordings))
    tmp = Path(tempfile.mkdtemp(prefix=".synthetic.", suffix=".tmp", dir=out))
    try:
        names: list[str] = []
        for rec_id, rng in enumerate(streams, start=1):
            lay = _layout(rng)
            frames, rows, veh = _simulate(rng, n_frames, lay, q, sim)
            tracks, meta, override = _tracks(frames, rows, veh, lay, sim["road_length"])
            rec_meta = _recording_meta(rec_id, rng, lay, meta, n_frames)
            stem = f"{rec_id:02d}_"
            _csv(tracks, tmp / f"{stem}tracks.csv")
            _csv(meta, tmp / f"{stem}tracksMeta.csv")
            rec_meta.to_csv(tmp / f"{stem}recordingMeta.csv", index=False, float_format="%.2f",
                            lineterminator="\n")
            truth = pd.DataFrame({"id": tracks["id"], "frame": tracks["frame"],
                                  "override": override})
            _csv(truth, tmp / f"{stem}truth.csv")
            names += [f"{stem}{kind}.csv" for kind in ("tracks", "tracksMeta", "recordingMeta",
                                                       "truth")]
        manifest = {
            "generator": GENERATOR, "version": VERSION, "params": q, "simulation": sim,
            "action_offset": 0, "dhw_definition": "front_to_rear", "seed": int(seed),
            "recordings": int(recordings), "duration_s": float(duration_s),
        }
        (tmp / "truth.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        names.append("truth.json")
        paths = []
        for name in names:
            os.replace(tmp / name, out / name)
            paths.append(out / name)
        return paths
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
