"""Reader and validator of highD recordings: tracks, tracksMeta and recordingMeta CSVs."""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from tailq.errors import InputError

__all__ = [
    "TRACKS_COLUMNS",
    "TRACKS_META_COLUMNS",
    "RECORDING_META_COLUMNS",
    "TRUTH_COLUMNS",
    "ID_MAX",
    "Bound",
    "PLAUSIBLE",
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
_FILE_NAME = re.compile(r"^(\d+)_(tracks|tracksMeta|recordingMeta|truth)\.csv$")

# int32 range: keeps every id and frame exact in float64 and id/frame arithmetic far from int64
# overflow, and is orders of magnitude above any real recording (highD: < 10^5 ids and frames).
ID_MAX = 2**31 - 1


class Bound(NamedTuple):
    """Plausible interval of a column's values: ``[low, high]``, or ``(low, high]`` if open."""

    low: float
    high: float
    unit: str = ""
    low_open: bool = False

    def contains(self, values: np.ndarray) -> np.ndarray:
        """Elementwise membership; False for NaN, so one pass also rejects missing values."""
        above = values > self.low if self.low_open else values >= self.low
        return above & (values <= self.high)

    def __str__(self) -> str:
        def num(v: float) -> str:
            return str(int(v)) if float(v).is_integer() else f"{v:g}"

        unit = f" {self.unit}" if self.unit else ""
        return f"{'(' if self.low_open else '['}{num(self.low)}, {num(self.high)}]{unit}"


_ID = Bound(1, ID_MAX)  # highD numbers vehicles and recordings from 1
_REF = Bound(0, ID_MAX)  # another vehicle's id, 0 = none
_FRAME = Bound(1, ID_MAX)  # highD frames start at 1
_SPEED = Bound(-100.0, 100.0, "m/s")  # 360 km/h, far above any highway vehicle
_ACCEL = Bound(-50.0, 50.0, "m/s²")  # 5 g; emergency braking is about 1 g
_SIZE = Bound(0.0, 50.0, "m", low_open=True)  # a vehicle has a size; 50 m is beyond any truck
_POSITION = Bound(-1e5, 1e5, "m")  # highD sections are ~420 m; room for other image frames
_DISTANCE = Bound(-1e6, 1e6, "m")  # only keeps absurd magnitudes out; sentinels (0, -1) legal
_TIME = Bound(-1e6, 1e6, "s")

# Plausibility bounds by column name, in every file where the column occurs. Values outside are
# input errors: a finite but absurd number (1e300) would otherwise reach normalisation statistics
# and the manifest as Infinity. ttc and minTTC are deliberately absent (only finite): they are
# dhw / speed difference, legitimately huge near equal speeds (the generator writes > 1e7 s), and
# tailq recomputes TTC from the gap and speeds anyway.
PLAUSIBLE: dict[str, Bound] = {
    "id": _ID,
    "frame": _FRAME,
    "initialFrame": _FRAME,
    "finalFrame": _FRAME,
    "numFrames": Bound(1, ID_MAX),
    "precedingId": _REF,
    "followingId": _REF,
    "leftPrecedingId": _REF,
    "leftAlongsideId": _REF,
    "leftFollowingId": _REF,
    "rightPrecedingId": _REF,
    "rightAlongsideId": _REF,
    "rightFollowingId": _REF,
    "laneId": Bound(0, ID_MAX),  # the lane markings decide which ids exist, checked later
    "drivingDirection": Bound(1, 2),
    "numLaneChanges": Bound(0, ID_MAX),
    "override": Bound(0, 1),  # known-truth sidecar flag
    "x": _POSITION,
    "y": _POSITION,
    "width": _SIZE,  # vehicle length along x
    "height": _SIZE,  # vehicle width along y
    "xVelocity": _SPEED,
    "yVelocity": _SPEED,
    "precedingXVelocity": _SPEED,
    "minXVelocity": _SPEED,
    "maxXVelocity": _SPEED,
    "meanXVelocity": _SPEED,
    "xAcceleration": _ACCEL,
    "yAcceleration": _ACCEL,
    "frontSightDistance": _DISTANCE,
    "backSightDistance": _DISTANCE,
    "dhw": _DISTANCE,
    "minDHW": _DISTANCE,
    "traveledDistance": _DISTANCE,
    "thw": _TIME,
    "minTHW": _TIME,
    "frameRate": Bound(0.0, 1000.0, "Hz", low_open=True),
    "upperLaneMarkings": Bound(-1e4, 1e4, "m"),  # each marking's y
    "lowerLaneMarkings": Bound(-1e4, 1e4, "m"),
}
_INTEGER_COLUMNS = {
    "frame", "id", "precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
    "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId", "laneId",
    "initialFrame", "finalFrame", "numFrames", "drivingDirection", "numLaneChanges", "override",
}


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


def _recording_paths(root: Path, rec_id: int) -> dict[str, Path]:
    """Every file kind of recording ``rec_id`` under the name it has on disk.

    The id is matched by value, so ``2_``, ``02_`` and ``002_`` all name recording 2 and messages
    name the real file; a kind that is absent gets the prefix of its siblings (or ``NN``).
    """
    found: dict[str, list[str]] = {kind: [] for kind in (*_FILE_KINDS, "truth")}
    if root.is_dir():
        for p in root.iterdir():
            m = _FILE_NAME.match(p.name)
            if m and int(m.group(1)) == rec_id:
                found[m.group(2)].append(p.name)
    for kind, names in found.items():
        if len(names) > 1:
            raise InputError(f"recording {rec_id} has {len(names)} {kind} files:"
                             f" {', '.join(sorted(names))}", file=str(root))
    prefixes = [names[0].split("_", 1)[0] for names in found.values() if names]
    prefix = prefixes[0] if prefixes else f"{rec_id:02d}"
    return {kind: root / (names[0] if names else f"{prefix}_{kind}.csv")
            for kind, names in found.items()}


def recording_files(root: Path, rec_id: int, with_truth: bool = False) -> dict[str, Path]:
    """Paths of the three files of recording ``rec_id`` under ``root``, as named on disk (and
    of its known-truth sidecar ``truth`` with ``with_truth``)."""
    paths = _recording_paths(Path(root), int(rec_id))
    return {kind: paths[kind] for kind in (*_FILE_KINDS, *(("truth",) if with_truth else ()))}


def find_recordings(root: str | Path) -> list[int]:
    """Recording ids with at least one highD file in ``root``, sorted.

    A recording with a missing file is still listed so that reading it reports the gap.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("not a directory", file=str(root))
    ids = {int(m.group(1)) for p in root.iterdir()
           if (m := _FILE_NAME.match(p.name)) and m.group(2) != "truth"}
    if not ids:
        raise InputError("no highD recordings (NN_tracks.csv, ...) found", file=str(root))
    return sorted(ids)


@dataclass
class _Table:
    """A parsed CSV with what messages need to point into the file."""

    frame: pd.DataFrame
    path: Path
    data: bytes  # the file, kept so that only an error pays for placing rows in it
    n_rows: int

    @cached_property
    def file_rows(self) -> np.ndarray | None:
        return _file_rows(self.data, self.n_rows)

    def row(self, k: int) -> int:
        """File row (1 = the first line after the header) of parsed row ``k`` (0-based)."""
        return _file_row(self.file_rows, k)


def _file_row(file_rows: np.ndarray | None, k: int) -> int:
    return int(file_rows[k]) if file_rows is not None else int(k) + 1


def _line_ends(data: bytes) -> np.ndarray:
    """Byte offsets of the line terminators: LF, CRLF (at its LF) or a lone CR, as Arrow reads."""
    buf = np.frombuffer(data, dtype=np.uint8)
    lf = np.flatnonzero(buf == 10)
    cr = np.flatnonzero(buf == 13)
    return np.union1d(lf, cr[~np.isin(cr + 1, lf)])


def _file_rows(data: bytes, n_rows: int) -> np.ndarray | None:
    """File row of each parsed row, counting the blank lines that Arrow skips (error path only).

    None where the rows cannot be matched to lines: a quoted line break makes one row of two.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    ends = _line_ends(data)
    starts = np.r_[0, ends[:-1] + 1]
    crlf = (buf[ends] == 10) & (ends > starts) & (buf[np.maximum(ends - 1, 0)] == 13)
    empty = ends - starts - crlf == 0
    if not ends.size or ends[-1] + 1 < len(buf):  # a last line without terminator is not blank
        empty = np.r_[empty, False]
    rows = np.flatnonzero(~empty[1:]) + 1
    return rows if len(rows) == n_rows else None


def _shown(value: object) -> str:
    """A cell as written, quoted and shortened: a stray quote can make a cell the rest of a file."""
    text = str(value)
    return repr(text if len(text) <= 40 else text[:40] + "...")


def _check_utf8(data: bytes, path: Path) -> None:
    """Raise on the first invalid UTF-8 byte; only on the error path, as it costs a full decode."""
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as err:
        row = int(np.searchsorted(_line_ends(data[: err.start]), err.start))
        raise InputError(
            f"invalid UTF-8 byte 0x{data[err.start]:02x}", file=str(path), row=row
        ) from None


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise InputError("missing file of the recording's triple", file=str(path))
    data = path.read_bytes()
    if not data or data.isspace():
        raise InputError("file is empty", file=str(path))
    return data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte-order mark is not a column name


def _header(data: bytes, path: Path, columns: tuple[str, ...]) -> list[str]:
    """Column names of the first line, unquoted per RFC 4180; every schema column exactly once."""
    line = re.match(rb"[^\r\n]*", data).group()
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        _check_utf8(data, path)
        raise
    if not text.strip():
        raise InputError("the first line must be the header, found a blank line", file=str(path))
    try:
        header = [h.strip() for h in next(csv.reader([text], strict=True))]
    except csv.Error as err:
        raise InputError(f"malformed header: {err}", file=str(path)) from None
    for col in columns:
        if header.count(col) > 1:
            raise InputError(f"column appears {header.count(col)} times in the header",
                             file=str(path), column=col)
    missing = [c for c in columns if c not in header]
    if missing:
        extra = [h for h in header if h not in columns]
        hint = f" (found unexpected {', '.join(extra)})" if extra else ""
        raise InputError(f"missing column{hint}", file=str(path), column=missing[0])
    return header


def _read_options(header: list[str], use_threads: bool = True) -> pacsv.ReadOptions:
    # Our own names, not Arrow's reading of the header: the stripped and unquoted names are the
    # ones checked above, and include_columns can then never miss.
    return pacsv.ReadOptions(use_threads=use_threads, column_names=header, skip_rows=1)


def _read_strings(data: bytes, header: list[str], columns: Iterable[str]) -> pa.Table:
    """Columns as the text written, for messages; same rows as the typed parse.

    Serial: this runs just before an error ends the process, and an exit right after a threaded
    Arrow read can abort in C++ teardown ("terminate called ...") when torch is loaded too.
    """
    columns = list(columns)
    return pacsv.read_csv(
        pa.BufferReader(data), read_options=_read_options(header, use_threads=False),
        convert_options=pacsv.ConvertOptions(
            column_types={c: pa.string() for c in columns}, include_columns=columns,
            strings_can_be_null=False,
        ),
    )


def _raw_cell(data: bytes, header: list[str], column: str, k: int, parsed: float) -> str:
    try:
        return str(_read_strings(data, header, [column]).column(column)[k].as_py())
    except (pa.ArrowException, IndexError):
        return repr(parsed)


def _parse_csv(path: Path, columns: tuple[str, ...]) -> _Table:
    """Parse a highD CSV with its exact schema: numeric columns float64, finite and plausible."""
    data = _read_bytes(path)
    header = _header(data, path, columns)
    types = {c: (pa.string() if c in _TEXT_COLUMNS else pa.float64()) for c in columns}
    try:
        table = pacsv.read_csv(
            pa.BufferReader(data), read_options=_read_options(header),
            convert_options=pacsv.ConvertOptions(
                column_types=types, include_columns=list(columns), strings_can_be_null=False,
            ),
        )
    except pa.ArrowException as err:
        raise _explain_arrow_error(err, data, path, header, columns) from None
    if table.num_rows == 0:
        raise InputError("file has a header but no rows", file=str(path))
    parsed = _Table(pd.DataFrame(), path, data, table.num_rows)  # the frame comes last
    # Columns straight to numpy: pandas' own Arrow conversion costs as much as the parse.
    frame = {}
    for col in columns:
        column = table.column(col)
        if col in _TEXT_COLUMNS:
            breaks = pc.or_(pc.match_substring(column, "\n"), pc.match_substring(column, "\r"))
            if pc.any(breaks).as_py():
                k = pc.index(breaks, True).as_py()
                raise InputError("line break inside a quoted value", file=str(path), column=col,
                                 row=parsed.row(k))
            frame[col] = np.asarray(column.to_pylist(), dtype=object)
            continue
        values = column.to_numpy()  # nulls (empty cells) become NaN
        bound = PLAUSIBLE.get(col)
        ok = np.isfinite(values) if bound is None else bound.contains(values)
        if not ok.all():
            k = int(np.argmax(~ok))
            raw = _shown(_raw_cell(data, header, col, k, values[k]))
            message = (f"missing, NaN or infinite value {raw}" if not np.isfinite(values[k])
                       else f"value {raw} outside the plausible range {bound}")
            raise InputError(message, file=str(path), column=col, row=parsed.row(k))
        if col in _INTEGER_COLUMNS:
            fraction = values != np.round(values)
            if fraction.any():
                k = int(np.argmax(fraction))
                raw = _shown(_raw_cell(data, header, col, k, values[k]))
                raise InputError(f"expected an integer, got {raw}", file=str(path), column=col,
                                 row=parsed.row(k))
        frame[col] = values
    parsed.frame = pd.DataFrame(frame, copy=False)
    return parsed


def _explain_arrow_error(
    err: pa.ArrowException, data: bytes, path: Path, header: list[str], columns: tuple[str, ...]
) -> InputError:
    """Locate what Arrow rejected: a non-numeric cell, else a row with a wrong field count."""
    _check_utf8(data, path)  # Arrow rejects bad bytes too, but cannot say where they are
    message = str(err)
    conversion = re.search(r"CSV conversion error to \w+: invalid value '(.*)'\Z", message, re.S)
    if conversion:
        value = conversion.group(1)
        index = re.search(r"In CSV column #(\d+)", message)
        named = header[int(index.group(1))] if index and int(index.group(1)) < len(header) else None
        candidates = [named] if named in columns else [c for c in columns if c not in _TEXT_COLUMNS]
        try:
            strings = _read_strings(data, header, candidates)
        except pa.ArrowException:
            strings = None
        for col in candidates if strings is not None else ():
            k = pc.index(strings.column(col), value).as_py()
            if k >= 0:
                return InputError(f"non-numeric value {_shown(value)}", file=str(path),
                                  column=col, row=_file_row(_file_rows(data, strings.num_rows), k))
    return _locate_bad_row(data, path, header, message)


def _locate_bad_row(data: bytes, path: Path, header: list[str], message: str) -> InputError:
    """Slow path after a failed fast parse: find the first row with a wrong field count."""
    reader = csv.reader(io.StringIO(data.decode("utf-8"), newline=""))  # UTF-8 checked already
    try:
        next(reader)
        for fields in reader:
            if fields and len(fields) != len(header):  # [] is a blank line, which Arrow skips
                return InputError(
                    f"expected {len(header)} fields, found {len(fields)}"
                    " (truncated or malformed row)",
                    file=str(path), row=reader.line_num - 1,
                )
    except csv.Error as err:
        return InputError(f"malformed CSV: {err}", file=str(path), row=reader.line_num - 1)
    return InputError(f"could not parse the CSV: {message.splitlines()[0] if message else ''}",
                      file=str(path))


def _read_truth(path: Path, tracks: pd.DataFrame, tracks_path: Path) -> pd.DataFrame | None:
    """The known-truth sidecar: exactly one row per tracks row."""
    if not path.is_file():
        return None
    table = _parse_csv(path, TRUTH_COLUMNS)
    truth = table.frame.astype({"id": np.int64, "frame": np.int64, "override": bool})
    # A missing or extra row would silently turn overrides into ordinary samples downstream.
    # Ids and frames are in [0, ID_MAX] here, so these int64 keys are exact and collision-free.
    keys = truth["id"].to_numpy() * (ID_MAX + 1) + truth["frame"].to_numpy()
    wanted = tracks["id"].to_numpy() * (ID_MAX + 1) + tracks["frame"].to_numpy()
    dup = pd.Series(keys).duplicated().to_numpy()
    extra = ~np.isin(keys, wanted)
    for bad, column, what in ((dup, "frame", "duplicate row"),
                              (extra, "id", f"no such row in {tracks_path.name}")):
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"{what}: vehicle {keys[k] // (ID_MAX + 1)} in frame"
                             f" {keys[k] % (ID_MAX + 1)}", file=str(path), column=column,
                             row=table.row(k))
    missing = ~np.isin(wanted, keys)
    if missing.any():
        k = int(np.argmax(missing))
        raise InputError(f"no row for vehicle {wanted[k] // (ID_MAX + 1)} in frame"
                         f" {wanted[k] % (ID_MAX + 1)} of {tracks_path.name}", file=str(path))
    return truth


def _markings(value: str, path: Path, column: str) -> np.ndarray:
    parts = [v.strip() for v in str(value).split(";") if v.strip()]
    try:
        marks = np.array([float(v) for v in parts], dtype=np.float64)
    except ValueError:
        raise InputError(f"lane markings must be ';'-separated numbers, got {_shown(value)}",
                         file=str(path), column=column, row=1) from None
    bad = ~PLAUSIBLE[column].contains(marks)
    if bad.any():
        raise InputError(f"lane marking {_shown(parts[int(np.argmax(bad))])} outside the"
                         f" plausible range {PLAUSIBLE[column]}", file=str(path), column=column,
                         row=1)
    if len(marks) < 2 or np.any(np.diff(marks) <= 0):
        raise InputError(f"need >= 2 increasing lane markings, got {_shown(value)}",
                         file=str(path), column=column, row=1)
    return marks


def _check_tracks(t: _Table, m: _Table) -> np.ndarray:
    """Structural consistency: meta vs tracks, contiguous frames, preceding vehicles present.

    Returns the tracksMeta row (0-based) of every tracks row. Ids and frames are integers in
    ``[0, ID_MAX]`` here (checked while parsing), so int64 holds them exactly.
    """
    tracks, meta = t.frame, m.frame
    tpath, mpath = str(t.path), str(m.path)
    meta_ids = meta["id"].to_numpy().astype(np.int64)
    dup = meta["id"].duplicated().to_numpy()
    if dup.any():
        raise InputError("duplicate vehicle id", file=mpath, column="id",
                         row=m.row(int(np.argmax(dup))))

    row_ids = tracks["id"].to_numpy().astype(np.int64)
    row_frames = tracks["frame"].to_numpy().astype(np.int64)
    for col in ("precedingId", "followingId"):
        own = tracks[col].to_numpy().astype(np.int64) == row_ids
        if own.any():
            k = int(np.argmax(own))
            raise InputError(f"vehicle {row_ids[k]} is its own {col}", file=tpath, column=col,
                             row=t.row(k))

    order = np.lexsort((row_frames, row_ids))
    ids, frames = row_ids[order], row_frames[order]
    same = ids[1:] == ids[:-1]
    gap = same & (frames[1:] - frames[:-1] != 1)
    if gap.any():
        k = int(np.argmax(gap)) + 1
        step = frames[k] - frames[k - 1]
        what = "duplicate frame" if step == 0 else f"frame gap ({frames[k - 1]} -> {frames[k]})"
        raise InputError(f"{what} in track {ids[k]}", file=tpath, column="frame",
                         row=t.row(order[k]))

    starts = np.r_[0, np.flatnonzero(~same) + 1]
    track_ids = ids[starts]  # sorted, unique
    first, last = frames[starts], frames[np.r_[starts[1:] - 1, len(ids) - 1]]
    counts = np.diff(np.r_[starts, len(ids)])
    meta_order = np.argsort(meta_ids, kind="stable")
    pos = np.searchsorted(meta_ids[meta_order], track_ids).clip(0, len(meta_ids) - 1)
    unknown = meta_ids[meta_order][pos] != track_ids
    if unknown.any():
        k = int(np.argmax(unknown))
        raise InputError(f"vehicle {track_ids[k]} has no row in {m.path.name}", file=tpath,
                         column="id", row=t.row(order[starts[k]]))
    meta_row = meta_order[pos]  # of each track
    for col, observed in (("initialFrame", first), ("finalFrame", last), ("numFrames", counts)):
        expected = meta[col].to_numpy()[meta_row].astype(np.int64)
        bad = expected != observed
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(
                f"{col} of vehicle {track_ids[k]} is {expected[k]} but its track in"
                f" {t.path.name} says {int(observed[k])}", file=mpath, column=col,
                row=m.row(meta_row[k]),
            )
    absent = ~np.isin(meta_ids, track_ids)
    if absent.any():
        k = int(np.argmax(absent))
        raise InputError(f"vehicle {meta_ids[k]} has no rows in {t.path.name}", file=mpath,
                         column="id", row=m.row(k))

    # A leader is present in a frame iff the frame lies in its track's [first, last]: tracks are
    # contiguous (checked above), so no (id, frame) key arithmetic, which could collide.
    preceding = tracks["precedingId"].to_numpy().astype(np.int64)
    has = np.flatnonzero(preceding != 0)
    if has.size:
        wanted, at = preceding[has], row_frames[has]
        p = np.searchsorted(track_ids, wanted).clip(0, len(track_ids) - 1)
        present = (track_ids[p] == wanted) & (first[p] <= at) & (at <= last[p])
        if not present.all():
            k = int(np.argmax(~present))
            raise InputError(f"precedingId {wanted[k]} is not present in frame {at[k]}",
                             file=tpath, column="precedingId", row=t.row(has[k]))

    per_row = np.empty(len(row_ids), dtype=np.int64)
    per_row[order] = np.repeat(meta_row, counts)
    return per_row


def _check_lanes(t: _Table, m: _Table, meta_row: np.ndarray, markings: Path, n_upper: int,
                 n_lower: int) -> None:
    """laneIds exist in the lane markings and lie on their vehicle's side of the median."""
    lane = t.frame["laneId"].to_numpy().astype(np.int64)
    bad = (lane < 2) | (lane > n_upper + n_lower + 2) | (lane == n_upper + 2)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(
            f"laneId {lane[k]} outside the {n_upper}+{n_lower} lanes of the lane markings in"
            f" {markings.name}", file=str(t.path), column="laneId", row=t.row(k),
        )
    direction = m.frame["drivingDirection"].to_numpy().astype(np.int64)[meta_row]
    contra = (lane <= n_upper + 1) != (direction == 1)
    if not contra.any():
        return
    k = int(np.argmax(contra))
    ids = t.frame["id"].to_numpy()
    vid, d = int(ids[k]), int(direction[k])
    sides = (f"direction 1 drives in lanes 2..{n_upper + 1},"
             f" 2 in {n_upper + 3}..{n_upper + n_lower + 2}")
    if contra[ids == vid].all():  # every row disagrees: the meta row is the likelier culprit
        raise InputError(f"drivingDirection {d} of vehicle {vid} contradicts all its laneIds in"
                         f" {t.path.name} ({sides})", file=str(m.path),
                         column="drivingDirection", row=m.row(int(meta_row[k])))
    raise InputError(f"laneId {lane[k]} contradicts drivingDirection {d} of vehicle {vid} in"
                     f" {m.path.name} ({sides})", file=str(t.path), column="laneId",
                     row=t.row(k))


def read_recording(root: str | Path, rec_id: int) -> Recording:
    """Read and validate one recording; raises :class:`InputError` naming file, column and row."""
    root = Path(root)
    paths = _recording_paths(root, int(rec_id))
    for kind in _FILE_KINDS:
        if not paths[kind].is_file():
            raise InputError("missing file of the recording's triple", file=str(paths[kind]))
    rec = _parse_csv(paths["recordingMeta"], RECORDING_META_COLUMNS)
    if len(rec.frame) != 1:
        raise InputError(f"expected exactly one data row, found {len(rec.frame)}",
                         file=str(rec.path), row=rec.row(1))
    rec_meta = {k: (v.item() if hasattr(v, "item") else v) for k, v in rec.frame.iloc[0].items()}
    frame_rate = float(rec_meta["frameRate"])
    upper = _markings(rec_meta["upperLaneMarkings"], rec.path, "upperLaneMarkings")
    lower = _markings(rec_meta["lowerLaneMarkings"], rec.path, "lowerLaneMarkings")
    meta = _parse_csv(paths["tracksMeta"], TRACKS_META_COLUMNS)
    tracks = _parse_csv(paths["tracks"], TRACKS_COLUMNS)
    meta_row = _check_tracks(tracks, meta)
    _check_lanes(tracks, meta, meta_row, rec.path, len(upper) - 1, len(lower) - 1)
    frame = tracks.frame
    del tracks, meta_row  # and the file's bytes, kept for messages only, before the copies below
    int_cols = ["frame", "id", "precedingId", "followingId", "laneId"]
    frame = frame.astype({c: np.int64 for c in int_cols})
    frame = frame.sort_values(["id", "frame"], kind="stable").reset_index(drop=True)
    tracks_meta = meta.frame.astype({"id": np.int64, "drivingDirection": np.int64})
    truth = _read_truth(paths["truth"], frame, paths["tracks"])
    files = [paths[kind] for kind in _FILE_KINDS] + ([paths["truth"]] if truth is not None else [])
    return Recording(
        id=int(rec_id), frame_rate=frame_rate, upper_markings=upper, lower_markings=lower,
        tracks=frame, tracks_meta=tracks_meta, recording_meta=rec_meta, truth=truth, files=files,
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
