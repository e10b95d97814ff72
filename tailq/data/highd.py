"""Reader and validator of highD recordings: tracks, tracksMeta and recordingMeta CSVs."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pacsv

from tailq.errors import InputError

__all__ = [
    "TRACKS_COLUMNS",
    "TRACKS_META_COLUMNS",
    "RECORDING_META_COLUMNS",
    "TRUTH_COLUMNS",
    "Recording",
    "find_recordings",
    "recording_files",
    "read_recording",
    "read_truth_json",
]

TRACKS_COLUMNS = (
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
    "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
    "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
    "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId", "laneId",
)
TRACKS_META_COLUMNS = (
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
    "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity",
    "minDHW", "minTHW", "minTTC", "numLaneChanges",
)
RECORDING_META_COLUMNS = (
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime", "duration",
    "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars", "numTrucks",
    "upperLaneMarkings", "lowerLaneMarkings",
)
TRUTH_COLUMNS = ("id", "frame", "override")  # known-truth generator sidecar, absent in real highD

_TEXT_COLUMNS = {"class", "month", "weekDay", "startTime", "upperLaneMarkings", "lowerLaneMarkings"}
_FILE_KINDS = ("tracks", "tracksMeta", "recordingMeta")


@dataclass
class Recording:
    """One validated highD recording; DataFrames keep highD's own column names and signs."""

    id: int
    frame_rate: float  # Hz
    upper_markings: np.ndarray  # (nU+1,) y of the upper lane markings, m
    lower_markings: np.ndarray  # (nL+1,) y of the lower lane markings, m
    tracks: pd.DataFrame  # one row per (frame, id), sorted by (id, frame)
    tracks_meta: pd.DataFrame  # one row per id
    recording_meta: dict
    truth: pd.DataFrame | None = None  # (id, frame, override) of the known-truth generator
    files: list[Path] = field(default_factory=list)

    @property
    def n_upper(self) -> int:
        """Number of lanes in the upper half (driving direction 1)."""
        return len(self.upper_markings) - 1

    @property
    def n_lower(self) -> int:
        """Number of lanes in the lower half (driving direction 2)."""
        return len(self.lower_markings) - 1


def recording_files(root: Path, rec_id: int) -> dict[str, Path]:
    """Paths of the three files of recording ``rec_id`` under ``root``."""
    return {kind: Path(root) / f"{rec_id:02d}_{kind}.csv" for kind in _FILE_KINDS}


def find_recordings(root: str | Path) -> list[int]:
    """Recording ids with at least one highD file in ``root``, sorted.

    A recording with a missing file is still listed so that reading it reports the gap.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("not a directory", file=str(root))
    pattern = re.compile(r"^(\d+)_(tracks|tracksMeta|recordingMeta)\.csv$")
    ids = {int(m.group(1)) for p in root.iterdir() if (m := pattern.match(p.name))}
    if not ids:
        raise InputError("no highD recordings (NN_tracks.csv, ...) found", file=str(root))
    return sorted(ids)


def _check_utf8(data: bytes, path: Path) -> None:
    """Raise on the first invalid UTF-8 byte; only on the error path, as it costs a full decode."""
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise InputError(
            f"invalid UTF-8 byte 0x{data[err.start]:02x}", file=str(path), row=line - 1
        ) from None


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise InputError("missing file of the recording's triple", file=str(path))
    data = path.read_bytes()
    if not data or data.isspace():
        raise InputError("file is empty", file=str(path))
    return data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte-order mark is not a column name


def _locate_bad_row(data: bytes, path: Path, columns: tuple[str, ...]) -> InputError:
    """Slow path after a failed fast parse: find the first row with a wrong field count."""
    text = data.decode("utf-8")
    lines = text.splitlines()
    for row, line in enumerate(lines[1:], start=1):
        if len(line.split(",")) != len(columns):
            return InputError(
                f"expected {len(columns)} fields, found {len(line.split(','))}"
                " (truncated or malformed row)",
                file=str(path), row=row,
            )
    return InputError("could not parse the CSV", file=str(path))


def _parse_csv(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    """Parse a highD CSV with its exact schema: every numeric column float64, finite, present."""
    data = _read_bytes(path)
    end = data.find(b"\n")
    try:
        header = data[: len(data) if end < 0 else end].decode("utf-8").strip().split(",")
    except UnicodeDecodeError:
        _check_utf8(data, path)
        raise
    header = [h.strip() for h in header]
    missing = [c for c in columns if c not in header]
    if missing:
        extra = [h for h in header if h not in columns]
        hint = f" (found unexpected {', '.join(extra)})" if extra else ""
        raise InputError(f"missing column{hint}", file=str(path), column=missing[0])
    types = {c: (pa.string() if c in _TEXT_COLUMNS else pa.float64()) for c in columns}
    try:
        table = pacsv.read_csv(
            pa.BufferReader(data),
            read_options=pacsv.ReadOptions(use_threads=True),
            convert_options=pacsv.ConvertOptions(
                column_types=types, include_columns=list(columns), strings_can_be_null=False,
            ),
        )
    except pa.ArrowInvalid as err:
        raise _explain_arrow_error(err, data, path, columns) from None
    if table.num_rows == 0:
        raise InputError("file has a header but no rows", file=str(path))
    # Columns straight to numpy: pandas' own Arrow conversion costs as much as the parse.
    frame = {}
    for col in columns:
        column = table.column(col)
        if col in _TEXT_COLUMNS:
            frame[col] = np.asarray(column.to_pylist(), dtype=object)
            continue
        values = column.to_numpy()  # nulls (empty cells) become NaN
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argmax(bad)) + 1
            raise InputError("missing, NaN or infinite value", file=str(path), column=col, row=row)
        frame[col] = values
    return pd.DataFrame(frame, copy=False)


def _explain_arrow_error(
    err: pa.ArrowInvalid, data: bytes, path: Path, columns: tuple[str, ...]
) -> InputError:
    _check_utf8(data, path)  # Arrow rejects bad bytes too, but cannot say where they are
    message = str(err)
    conversion = re.search(r"CSV conversion error to \w+: invalid value '([^']*)'", message)
    if conversion:
        table = pacsv.read_csv(
            pa.BufferReader(data),
            convert_options=pacsv.ConvertOptions(
                column_types={c: pa.string() for c in columns}, include_columns=list(columns),
            ),
        )
        for col in columns:
            if col in _TEXT_COLUMNS:
                continue
            raw = table.column(col).to_pandas()
            parsed = pd.to_numeric(raw, errors="coerce")
            bad = parsed.isna() & raw.notna() & (raw.str.strip().str.lower() != "nan")
            if bad.any():
                row = int(np.argmax(bad.to_numpy())) + 1
                return InputError(
                    f"non-numeric value {raw[bad].iloc[0]!r}", file=str(path), column=col, row=row
                )
    return _locate_bad_row(data, path, columns)


def _read_truth(root: Path, rec_id: int) -> pd.DataFrame | None:
    path = root / f"{rec_id:02d}_truth.csv"
    if not path.is_file():
        return None
    truth = _parse_csv(path, TRUTH_COLUMNS)
    return truth.astype({"id": np.int64, "frame": np.int64, "override": bool})


def _markings(value: str, path: Path, column: str) -> np.ndarray:
    try:
        marks = np.array([float(v) for v in str(value).split(";") if v.strip()], dtype=np.float64)
    except ValueError:
        raise InputError(f"lane markings must be ';'-separated numbers, got {value!r}",
                         file=str(path), column=column, row=1) from None
    if len(marks) < 2 or np.any(np.diff(marks) <= 0):
        raise InputError(f"need >= 2 increasing lane markings, got {value!r}",
                         file=str(path), column=column, row=1)
    return marks


def _check_tracks(tracks: pd.DataFrame, meta: pd.DataFrame, tpath: Path, mpath: Path) -> None:
    """Structural consistency: meta vs tracks, contiguous frames, preceding vehicles present."""
    for col in ("frame", "id", "precedingId", "laneId"):
        values = tracks[col].to_numpy()
        bad = values != np.round(values)
        if bad.any():
            raise InputError("expected an integer", file=str(tpath), column=col,
                             row=int(np.argmax(bad)) + 1)
    dup = meta["id"].duplicated().to_numpy()
    if dup.any():
        raise InputError("duplicate vehicle id", file=str(mpath), column="id",
                         row=int(np.argmax(dup)) + 1)
    direction = meta["drivingDirection"].to_numpy()
    bad = ~np.isin(direction, (1, 2))
    if bad.any():
        raise InputError("drivingDirection must be 1 or 2", file=str(mpath),
                         column="drivingDirection", row=int(np.argmax(bad)) + 1)

    file_row = np.arange(1, len(tracks) + 1)
    order = np.lexsort((tracks["frame"].to_numpy(), tracks["id"].to_numpy()))
    ids = tracks["id"].to_numpy()[order].astype(np.int64)
    frames = tracks["frame"].to_numpy()[order].astype(np.int64)
    rows = file_row[order]
    same = ids[1:] == ids[:-1]
    gap = same & (frames[1:] - frames[:-1] != 1)
    if gap.any():
        k = int(np.argmax(gap)) + 1
        step = frames[k] - frames[k - 1]
        what = "duplicate frame" if step == 0 else f"frame gap ({frames[k - 1]} -> {frames[k]})"
        raise InputError(f"{what} in track {ids[k]}", file=str(tpath), column="frame",
                         row=int(rows[k]))

    starts = np.r_[0, np.flatnonzero(~same) + 1]
    track_ids = ids[starts]
    first, last = frames[starts], frames[np.r_[starts[1:] - 1, len(ids) - 1]]
    counts = np.diff(np.r_[starts, len(ids)])
    meta_by_id = meta.set_index(meta["id"].astype(np.int64))
    unknown = ~np.isin(track_ids, meta_by_id.index.to_numpy())
    if unknown.any():
        k = int(np.argmax(unknown))
        raise InputError(f"vehicle {track_ids[k]} has no row in {mpath.name}", file=str(tpath),
                         column="id", row=int(rows[starts[k]]))
    m = meta_by_id.loc[track_ids]
    meta_row = {int(v): i + 1 for i, v in enumerate(meta["id"].astype(np.int64))}
    for col, observed in (("initialFrame", first), ("finalFrame", last), ("numFrames", counts)):
        bad = m[col].to_numpy().astype(np.int64) != observed
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(
                f"{col} of vehicle {track_ids[k]} is {int(m[col].iloc[k])} but its track says"
                f" {int(observed[k])}", file=str(mpath), column=col,
                row=meta_row[int(track_ids[k])],
            )
    absent = ~np.isin(meta_by_id.index.to_numpy(), track_ids)
    if absent.any():
        k = int(np.argmax(absent))
        raise InputError("vehicle has no rows in the tracks file", file=str(mpath), column="id",
                         row=k + 1)

    key_scale = np.int64(frames.max() + 2)
    keys = np.sort(ids * key_scale + frames)
    preceding = tracks["precedingId"].to_numpy().astype(np.int64)
    has = preceding != 0
    if has.any():
        wanted = preceding[has] * key_scale + tracks["frame"].to_numpy()[has].astype(np.int64)
        pos = np.searchsorted(keys, wanted).clip(0, len(keys) - 1)
        missing = keys[pos] != wanted
        if missing.any():
            k = int(np.argmax(missing))
            row = int(np.flatnonzero(has)[k]) + 1
            raise InputError(
                f"precedingId {preceding[has][k]} is not present in frame"
                f" {int(tracks['frame'].to_numpy()[has][k])}",
                file=str(tpath), column="precedingId", row=row,
            )


def read_recording(root: str | Path, rec_id: int) -> Recording:
    """Read and validate one recording; raises :class:`InputError` naming file, column and row."""
    root = Path(root)
    paths = recording_files(root, rec_id)
    for path in paths.values():
        if not path.is_file():
            raise InputError("missing file of the recording's triple", file=str(path))
    rec_meta_df = _parse_csv(paths["recordingMeta"], RECORDING_META_COLUMNS)
    rec_meta = {k: (v.item() if hasattr(v, "item") else v) for k, v in rec_meta_df.iloc[0].items()}
    frame_rate = float(rec_meta["frameRate"])
    if frame_rate <= 0:
        raise InputError("frameRate must be positive", file=str(paths["recordingMeta"]),
                         column="frameRate", row=1)
    upper = _markings(rec_meta["upperLaneMarkings"], paths["recordingMeta"], "upperLaneMarkings")
    lower = _markings(rec_meta["lowerLaneMarkings"], paths["recordingMeta"], "lowerLaneMarkings")
    meta = _parse_csv(paths["tracksMeta"], TRACKS_META_COLUMNS)
    tracks = _parse_csv(paths["tracks"], TRACKS_COLUMNS)
    _check_tracks(tracks, meta, paths["tracks"], paths["tracksMeta"])
    n_upper, n_lower = len(upper) - 1, len(lower) - 1
    lane = tracks["laneId"].to_numpy()
    bad = (lane < 2) | (lane > n_upper + n_lower + 2) | (lane == n_upper + 2)
    if bad.any():
        raise InputError(
            f"laneId outside the {n_upper}+{n_lower} lanes of the lane markings",
            file=str(paths["tracks"]), column="laneId", row=int(np.argmax(bad)) + 1,
        )
    int_cols = ["frame", "id", "precedingId", "followingId", "laneId"]
    tracks = tracks.astype({c: np.int64 for c in int_cols})
    tracks = tracks.sort_values(["id", "frame"], kind="stable").reset_index(drop=True)
    meta = meta.astype({"id": np.int64, "drivingDirection": np.int64})
    truth = _read_truth(root, rec_id)
    files = list(paths.values()) + ([root / f"{rec_id:02d}_truth.csv"] if truth is not None else [])
    return Recording(
        id=int(rec_id), frame_rate=frame_rate, upper_markings=upper, lower_markings=lower,
        tracks=tracks, tracks_meta=meta, recording_meta=rec_meta, truth=truth, files=files,
    )


def read_truth_json(root: str | Path) -> dict | None:
    """The known-truth generator's ``truth.json`` in ``root``, or None for real data."""
    path = Path(root) / "truth.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"not valid JSON: {err}", file=str(path)) from None

