"""highD reader: schema, signs, lanes, DHW verdict and every malformation's message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import EDGE, run_cli

from tailq.data.highd import TRACKS_COLUMNS, read_recording
from tailq.data.lanes import lane_id_from_y, lanes_left_right
from tailq.data.samples import SampleFilters, recording_samples
from tailq.errors import InputError

LOOSE = SampleFilters(stride=1, min_follow_s=0.5, lane_change_margin_s=0.4)


def test_schema_and_sorting():
    rec = read_recording(EDGE, 1)
    assert tuple(rec.tracks.columns) == TRACKS_COLUMNS
    assert rec.n_upper == 2 and rec.n_lower == 2 and rec.frame_rate == 25
    assert rec.tracks[["id", "frame"]].apply(tuple, axis=1).is_monotonic_increasing


def test_signs_in_direction_of_travel():
    samples, _ = recording_samples(read_recording(EDGE, 1), "2d", LOOSE)
    v1 = samples[samples.vehicle_id == 1]  # direction 1: xVelocity -30 -> v_ego +30
    assert (v1.driving_direction == 1).all()
    assert np.allclose(v1.v_ego.iloc[0], 30.0) and np.allclose(v1.v_lead, 32.0)
    assert np.allclose(v1.a_lon, -0.5)  # xAcceleration +0.5 brakes a vehicle moving toward -x
    assert (v1.ttc_inv < 0).all()  # highD ttc < 0: the leader pulls away
    v4 = samples[samples.vehicle_id == 4]  # direction 2, closing in on the truck
    assert (v4.ttc_inv > 0).all() and np.allclose(v4.v_ego, 27.0)


def test_no_leader_rows_are_not_samples():
    samples, _ = recording_samples(read_recording(EDGE, 1), "1d", LOOSE)
    assert set(samples.vehicle_id) == {1, 4}  # 2 and 3 drive alone (precedingId 0)


def test_lateral_sign_left_of_travel_positive():
    rec = read_recording(EDGE, 1)
    from tailq.data.samples import longitudinal_kinematics

    kin = longitudinal_kinematics(rec)
    truck = (rec.tracks.id == 3).to_numpy()  # direction 2 moves to +y: to its right
    v_lat = -rec.tracks.yVelocity.to_numpy()[truck]
    assert v_lat.min() < -0.1 and v_lat.max() <= 1e-9
    assert np.allclose(kin["a_lat"][truck], -rec.tracks.yAcceleration.to_numpy()[truck])


def test_lane_counts_and_lane_from_y_centres():
    rec = read_recording(EDGE, 1)
    t = rec.tracks
    centre = t.y.to_numpy() + t.height.to_numpy() / 2
    assert (lane_id_from_y(centre, rec.upper_markings, rec.lower_markings) == t.laneId).all()
    left, right = lanes_left_right(t.laneId.to_numpy(), np.where(t.id <= 2, 1, 2), 2, 2)
    assert set(zip(t.laneId, left, right, strict=True)) == {(3, 0, 1), (5, 0, 1), (6, 1, 0)}


def test_lane_change_window_excluded():
    samples, _ = recording_samples(read_recording(EDGE, 1), "1d", LOOSE)
    assert samples[samples.vehicle_id == 4].frame.max() < 50  # leader left the lane at frame 50


def test_dhw_verdict_front_to_rear():
    _, check = recording_samples(read_recording(EDGE, 1), "1d", LOOSE)
    assert check.verdict() == "front_to_rear" and check.rows > 100


def test_dhw_verdict_front_to_front(edge_copy: Path):
    tracks = pd.read_csv(edge_copy / "01_tracks.csv")
    lead = tracks.precedingId != 0
    tracks.loc[lead, "dhw"] += 4.5  # leaders are 4.5 m cars in the lanes that have followers
    tracks.loc[lead & (tracks.id == 4), "dhw"] += 12.0 - 4.5  # vehicle 4 follows the 12 m truck
    tracks.to_csv(edge_copy / "01_tracks.csv", index=False)
    _, check = recording_samples(read_recording(edge_copy, 1), "1d", LOOSE)
    assert check.verdict() == "front_to_front"


def test_dhw_fitting_neither_warns(edge_copy: Path, tmp_path: Path):
    tracks = pd.read_csv(edge_copy / "01_tracks.csv")
    tracks.loc[tracks.precedingId != 0, "dhw"] *= 1.5
    tracks.to_csv(edge_copy / "01_tracks.csv", index=False)
    proc = run_cli("prepare", "data=highd", f"data.root={edge_copy}", f"paths.root={tmp_path}/o",
                   "data.stride=1", "data.min_follow_s=0.5", "split.fractions.test=0", cwd=tmp_path)
    assert "warning" in proc.stderr and "neither" in proc.stderr


def _edit_line(path: Path, line: int, old: str, new: str) -> None:
    lines = path.read_text().splitlines(keepends=True)
    assert old in lines[line], lines[line]
    lines[line] = lines[line].replace(old, new, 1)
    path.write_text("".join(lines))


def _tracks_row(path: Path, vid: int, frame: int) -> int:
    """Line index (0 = header) of (vid, frame) in a tracks CSV."""
    df = pd.read_csv(path, usecols=["frame", "id"])
    return int(np.flatnonzero((df.id == vid) & (df.frame == frame))[0]) + 1


def _missing_file(d):
    (d / "01_tracksMeta.csv").unlink()
    return "01_tracksMeta.csv", "missing file"


def _renamed_column(d):
    _edit_line(d / "01_tracks.csv", 0, "xVelocity", "xVel")
    return "column xVelocity", "missing column"


def _non_numeric(d):
    _edit_line(d / "01_tracks.csv", 5, ",6.0000,", ",abc,")
    return "column y, row 5", "non-numeric value 'abc'"


def _nan(d):
    _edit_line(d / "01_tracks.csv", 6, ",6.0000,", ",nan,")
    return "column y, row 6", "NaN"


def _empty_cell(d):
    _edit_line(d / "01_tracks.csv", 9, ",6.0000,", ",,")
    return "column y, row 9", "missing"


def _empty_file(d):
    (d / "01_tracks.csv").write_text("")
    return "01_tracks.csv", "empty"


def _truncated(d):
    text = (d / "01_tracks.csv").read_text()
    (d / "01_tracks.csv").write_text(text[: len(text) - 40])
    return "row 400", "truncated"


def _meta_inconsistent(d):
    _edit_line(d / "01_tracksMeta.csv", 2, ",1,100,100,", ",1,100,99,")
    return "column numFrames, row 2", "numFrames of vehicle 2"


def _frame_gap(d):
    path = d / "01_tracks.csv"
    lines = path.read_text().splitlines(keepends=True)
    k = _tracks_row(path, 3, 50)
    del lines[k]
    path.write_text("".join(lines))
    return "column frame", "frame gap (49 -> 51) in track 3"


def _absent_leader(d):
    path = d / "01_tracks.csv"
    k = _tracks_row(path, 1, 10)
    _edit_line(path, k, ",2,0,0,0,0,0,0,0,3", ",9,0,0,0,0,0,0,0,3")
    return f"column precedingId, row {k}", "precedingId 9 is not present in frame 10"


def _non_utf8(d):
    path = d / "01_recordingMeta.csv"
    path.write_bytes(path.read_bytes().replace(b"Tue", b"T\xffe"))
    return "01_recordingMeta.csv", "invalid UTF-8 byte 0xff"


MALFORMATIONS = [_missing_file, _renamed_column, _non_numeric, _nan, _empty_cell, _empty_file,
                 _truncated, _meta_inconsistent, _frame_gap, _absent_leader, _non_utf8]


@pytest.mark.parametrize("break_it", MALFORMATIONS, ids=lambda f: f.__name__.strip("_"))
def test_malformation_is_reported(break_it, edge_copy: Path):
    where, what = break_it(edge_copy)
    with pytest.raises(InputError) as err:
        read_recording(edge_copy, 1)
    assert where in str(err.value) and what in str(err.value)


@pytest.mark.parametrize("break_it", [_non_numeric, _frame_gap, _non_utf8],
                         ids=lambda f: f.__name__.strip("_"))
def test_malformation_cli_exit_2_nothing_written(break_it, edge_copy: Path, tmp_path: Path):
    where, what = break_it(edge_copy)
    out = tmp_path / "out"
    proc = run_cli("prepare", "data=highd", f"data.root={edge_copy}", f"paths.root={out}",
                   cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    assert where in proc.stderr and what in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not (out / "prepared").exists() or not any((out / "prepared").iterdir())


def test_byte_order_mark_and_crlf_are_accepted(edge_copy: Path):
    path = edge_copy / "01_tracks.csv"
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes().replace(b"\n", b"\r\n"))
    rec = read_recording(edge_copy, 1)
    assert tuple(rec.tracks.columns) == TRACKS_COLUMNS and len(rec.tracks) == 400


def test_class_filter_ignores_case(edge_copy: Path):
    meta = pd.read_csv(edge_copy / "01_tracksMeta.csv")
    meta["class"] = meta["class"].str.lower()
    meta.to_csv(edge_copy / "01_tracksMeta.csv", index=False)
    samples, _ = recording_samples(read_recording(edge_copy, 1), "1d", LOOSE)
    assert set(samples.vehicle_id) == {1, 4}


def test_error_in_a_worker_process_is_reported(edge_copy: Path, tmp_path: Path):
    for name in ("tracks", "tracksMeta", "recordingMeta"):
        text = (edge_copy / f"01_{name}.csv").read_text()
        (edge_copy / f"02_{name}.csv").write_text(text.replace("\n1,25,", "\n2,25,", 1)
                                                  if name == "recordingMeta" else text)
    where, what = _frame_gap(edge_copy)
    (edge_copy / "01_tracks.csv").rename(edge_copy / "02_tracks.csv.broken")
    (edge_copy / "02_tracks.csv").rename(edge_copy / "01_tracks.csv")
    (edge_copy / "02_tracks.csv.broken").rename(edge_copy / "02_tracks.csv")
    out = tmp_path / "out"
    proc = run_cli("prepare", "data=highd", f"data.root={edge_copy}", f"paths.root={out}",
                   "workers=2", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "02_tracks.csv" in proc.stderr and where in proc.stderr and what in proc.stderr
    assert not (out / "prepared").exists() or not any((out / "prepared").iterdir())
