"""Orientation logs from phone sensor-logging apps, read into device -> ENU quaternions.

Two families are read (docs/import.md lists the exact layouts, docs/examples/ has one file each):

- **android**: the rotation-vector sensor (``TYPE_ROTATION_VECTOR``, ``TYPE_GAME_ROTATION_VECTOR``):
  ``values = [x, y, z, w]`` with ``(x, y, z) = axis * sin(angle / 2)`` and ``w = cos(angle / 2)``
  (``w`` optional: then ``w = sqrt(1 - x^2 - y^2 - z^2)``). It already is difftex's convention:
  device x right, y up the screen, z out of the screen; world x east, y north, z up.
- **ios**: CoreMotion's ``CMAttitude.quaternion`` (``CMQuaternion`` x, y, z, w). Its reference
  frames all have z vertical and x horizontal (``xMagneticNorthZVertical``/``xTrueNorthZVertical``:
  x north, so y west; ``xArbitrary[Corrected]ZVertical``: x wherever the phone's x pointed at the
  start). Device axes are the same as Android's. The rotation that takes north-west-up
  coordinates to east-north-up is +90 degrees about z, so ``q_enu = q_z(+90) * q_ios``.

A wrong heading convention only turns every orientation by one constant angle about the vertical:
the hemisphere spread of the views and their tilt from the vertical (all that difftex's stages use)
do not change, so an arbitrary-x iOS log is as good as a north-referenced one.

Times: a time column is found by name; its unit comes from the header (``time_ns``,
``timestamp(ms)``, ``motionTimestamp_sinceReboot(s)``) or, when the header does not say, from the
median sample interval (a 2-1000 Hz sensor). Times after 2001 in seconds are Unix epoch times.
"""

from __future__ import annotations

import csv
import io
import itertools
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry as quat
from ..errors import CaptureError
from ..safeio import UnsafeFileError, open_regular
from .formats import LOG_FORMATS, SYNC_MODES

log = logging.getLogger("difftex.importer")

#: larger logs are refused unread (an hour at 1 kHz with five columns is about 200 MB)
MAX_LOG_BYTES = 512 * 2**20
#: rows and values (rows x columns) kept: 8 bytes a value, so at most 200 MB of table
MAX_LOG_ROWS = 10_000_000
MAX_LOG_CELLS = 25_000_000
#: a line longer than this is no sensor sample
MAX_LOG_LINE = 1 << 20
#: CoreMotion's north-west-up reference -> east-north-up: +90 degrees about z
IOS_TO_ENU = quat.about_axis([0.0, 0.0, 1.0], math.pi / 2)
#: epoch seconds above this (2001-09-09) mean the clock is Unix time, not time since boot
EPOCH_THRESHOLD_S = 1.0e9
_UNIT_SECONDS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_UNIT_WORDS = {
    "ns": "ns",
    "nanos": "ns",
    "nanosecond": "ns",
    "nanoseconds": "ns",
    "us": "us",
    "\u00b5s": "us",
    "micros": "us",
    "microsecond": "us",
    "microseconds": "us",
    "ms": "ms",
    "millis": "ms",
    "millisecond": "ms",
    "milliseconds": "ms",
    "s": "s",
    "sec": "s",
    "secs": "s",
    "second": "s",
    "seconds": "s",
}
#: time column names in order of preference (normalised: lower case, letters and digits only,
#: units in brackets removed)
_TIME_NAMES = (
    "timestamp",
    "time",
    "t",
    "timestampns",
    "timens",
    "timestampus",
    "timeus",
    "timestampms",
    "timems",
    "timestamps",
    "times",
    "sensortimestamp",
    "eventtimestamp",
    "motiontimestampsincereboot",
    "motiontimestamp",
    "attitudetimestamp",
    "secondselapsed",
    "elapsedtime",
    "elapsed",
    "seconds",
    "sec",
)
_AXIS_NAME = re.compile(r"^(?P<prefix>[a-z0-9]*?)(?P<axis>[wxyz])$")
_VALUES_NAME = re.compile(r"^(?P<prefix>[a-z0-9]*?)values?(?P<index>[0-3])$")
_NOT_ORIENTATION = ("rate", "accel", "grav", "mag", "gyro", "acc", "euler", "location", "gps")


@dataclass
class OrientationLog:
    """A parsed log: ``times`` in seconds on the log's own clock, ``quaternions`` device -> ENU."""

    path: Path
    format: str  # "android" or "ios" (after auto-detection)
    layout: str  # what was read, for messages and capture metadata
    times: np.ndarray  # N, seconds, strictly increasing
    quaternions: np.ndarray  # N x 4, [w, x, y, z], consecutive samples in one hemisphere
    epoch: bool  # times are Unix epoch seconds
    dropped_rows: int = 0

    @property
    def interval(self) -> float:
        return float(np.median(np.diff(self.times))) if len(self.times) > 1 else 0.0

    def tolerance(self) -> float:
        """How far outside the logged span a frame may be and still take the end sample."""
        return max(0.05, 2.0 * self.interval)

    def at(self, t: float) -> np.ndarray | None:
        """Orientation at log time ``t`` (slerp between the samples around it), or None."""
        times = self.times
        tol = self.tolerance()
        if t < times[0]:
            return quat.canonical(self.quaternions[0]) if times[0] - t <= tol else None
        if t >= times[-1]:
            return quat.canonical(self.quaternions[-1]) if t - times[-1] <= tol else None
        i = int(np.searchsorted(times, t, side="right")) - 1
        frac = (t - times[i]) / (times[i + 1] - times[i])
        return quat.canonical(quat.slerp(self.quaternions[i], self.quaternions[i + 1], frac))

    def describe(self) -> dict:
        return {
            "log": str(self.path),
            "format": self.format,
            "layout": self.layout,
            "samples": int(len(self.times)),
            "clock": "epoch" if self.epoch else "relative",
            "span_s": round(float(self.times[-1] - self.times[0]), 3),
        }


@dataclass
class SyncResult:
    orientations: list  # per frame: np.ndarray [w,x,y,z] or None
    info: dict = field(default_factory=dict)


def _normalise_name(name: str) -> str:
    name = re.sub(r"[\(\[].*?[\)\]]", "", name.strip().lower())
    return re.sub(r"[^a-z0-9]", "", name)


def _unit_from_header(name: str) -> str | None:
    raw = name.strip().lower()
    bracket = re.search(r"[\(\[]\s*([a-z\u00b5]+)\s*[\)\]]", raw)
    if bracket and bracket.group(1) in _UNIT_WORDS:
        return _UNIT_WORDS[bracket.group(1)]
    tail = re.search(r"[_\-\s.]([a-z\u00b5]+)$", raw)
    if tail and tail.group(1) in _UNIT_WORDS:
        return _UNIT_WORDS[tail.group(1)]
    if "seconds" in raw or raw.startswith("sec"):
        return "s"
    return None


def _unit_from_interval(values: np.ndarray) -> str:
    """The unit that makes the median sample interval that of a 0.7-700 Hz sensor."""
    diffs = np.diff(values)
    diffs = diffs[diffs > 0]
    if len(diffs) == 0:
        return "s"
    d = float(np.median(diffs))
    for unit, limit in (("s", 1.5), ("ms", 1.5e3), ("us", 1.5e6)):
        if d < limit:
            return unit
    return "ns"


class _Table:
    """The log read as a header row and a float table, streamed: rows become float64 arrays
    a chunk at a time, so a 100 MB log never exists as millions of Python strings at once."""

    CHUNK = 65536

    def __init__(self, path: Path):
        self.path = path
        self.header: list[str] | None = None  # the first row, as text
        self.chunks: list[np.ndarray] = []
        self.pending: list[list[float]] = []
        self.rows = 0
        self.width = 0
        self.first_line = 0  # file line of the first row
        self.short_line: int | None = None  # file line of the first row shorter than the header

    def add(self, row: list[str], line: int, comma_decimals: bool) -> None:
        if self.header is None:
            self.header, self.first_line = row, line
            return
        if not any(c.strip() for c in row):
            return
        if self.short_line is None and len(row) < len(self.header):
            self.short_line = line
        self.width = max(self.width, len(row))
        self.rows += 1
        if (
            self.rows * max(self.width, len(self.header)) > MAX_LOG_CELLS
            or self.rows > MAX_LOG_ROWS
        ):
            raise CaptureError(
                f"the orientation log has more than {MAX_LOG_ROWS} rows or "
                f"{MAX_LOG_CELLS} values (at line {line})",
                self.path,
                fix="cut the log to the capture's time span",
            )
        if comma_decimals:  # decimal commas, as European locales write them
            row = [cell.replace(",", ".") for cell in row]
        self.pending.append([_to_float(c) for c in row])
        if len(self.pending) >= self.CHUNK:
            self._flush()

    def _flush(self) -> None:
        if self.pending:
            width = max(len(r) for r in self.pending)
            chunk = np.full((len(self.pending), width), np.nan)
            for i, row in enumerate(self.pending):
                chunk[i, : len(row)] = row
            self.chunks.append(chunk)
            self.pending = []

    def table(self, width: int) -> np.ndarray:
        """All rows after the first, padded with NaN to ``width`` columns."""
        self._flush()
        out = np.full((self.rows, width), np.nan)
        at = 0
        for chunk in self.chunks:
            out[at : at + len(chunk), : chunk.shape[1]] = chunk
            at += len(chunk)
        self.chunks = []
        return out


def _lines(text, counter: list[int]):
    """The lines that hold data (not blank, not '#' comments); ``counter[0]`` is the file line
    of the last one yielded."""
    number = 0
    while True:
        line = text.readline(MAX_LOG_LINE + 1)  # bounded: a file without newlines is one line
        if not line:
            return
        number += 1
        if len(line) > MAX_LOG_LINE:
            raise _LineTooLong(number)
        if line.strip() and not line.lstrip().startswith("#"):
            counter[0] = number
            yield line


class _LineTooLong(Exception):
    pass


def _read_table(path: Path, encoding: str) -> _Table:
    table = _Table(path)
    counter = [0]
    try:
        raw = open_regular(path, MAX_LOG_BYTES, what="orientation log")
    except UnsafeFileError as exc:
        if exc.reason == "does not exist":
            raise CaptureError(
                "orientation log not found", path, fix="check the --log path"
            ) from None
        raise CaptureError(
            f"cannot read the orientation log: it {exc.reason}",
            path,
            fix=exc.fix or "pass the log's CSV file",
        ) from None
    with raw, io.TextIOWrapper(raw, encoding=encoding, newline="") as text:
        lines = _lines(text, counter)
        try:
            first = next(lines, None)
            if first is None:
                raise CaptureError(
                    "the orientation log is empty",
                    path,
                    fix="export the log again; docs/import.md lists the accepted layouts",
                )
            counts = {d: first.count(d) for d in (",", ";", "\t", "|")}
            delimiter = max(counts, key=counts.get)
            if counts[delimiter] == 0:
                table.add(first.split(), counter[0], False)
                for line in lines:
                    table.add(line.split(), counter[0], False)
                return table
            rows = csv.reader(itertools.chain([first], lines), delimiter=delimiter)
            for row in rows:
                table.add(row, counter[0], delimiter != ",")
        except csv.Error as exc:
            raise CaptureError(
                f"the orientation log is not valid CSV at line {counter[0]}: {exc}",
                path,
                counter[0],
                fix="export the log again as CSV (no field over "
                f"{csv.field_size_limit()} characters)",
            ) from None
        except _LineTooLong as exc:
            raise CaptureError(
                f"line {exc.args[0]} of the orientation log is longer than "
                f"{MAX_LOG_LINE} characters",
                path,
                exc.args[0],
                fix="export the log again as CSV, one sample per line",
            ) from None
        except OSError as exc:
            raise CaptureError(
                f"cannot read the orientation log: {exc.strerror or exc}",
                path,
                fix="check the file",
            ) from None
    return table


def _rows(path: Path) -> _Table:
    """The log's rows: UTF-8 (with or without a BOM), else Latin-1, which decodes any byte."""
    try:
        return _read_table(path, "utf-8-sig")
    except UnicodeDecodeError:
        return _read_table(path, "latin-1")


def _to_float(cell: str) -> float:
    try:
        return float(cell)
    except (TypeError, ValueError):
        return math.nan


def _is_number(cell: str) -> bool:
    return not math.isnan(_to_float(cell)) or cell.strip().lower() == "nan"


def _orientation_columns(names: list[str]) -> tuple[dict[str, int], str] | None:
    """Columns of the best quaternion/rotation-vector group: ({axis: column}, prefix)."""
    groups: dict[str, dict[str, int]] = {}
    for col, name in enumerate(names):
        m = _AXIS_NAME.match(name)
        axis = m.group("axis") if m else None
        if m is None:
            m = _VALUES_NAME.match(name)
            axis = "xyzw"[int(m.group("index"))] if m else None
        if m is None:
            continue
        prefix = m.group("prefix")
        if any(word in prefix for word in _NOT_ORIENTATION):
            continue
        groups.setdefault(prefix, {}).setdefault(axis, col)

    def score(prefix: str) -> int:
        if "quat" in prefix:
            return 4
        if any(w in prefix for w in ("rotationvector", "rotvector", "rotvec")) or prefix == "rv":
            return 3
        if prefix in ("", "q") or "attitude" in prefix or "rot" in prefix:
            return 2
        if "value" in prefix:
            return 1
        return 0

    usable = [
        (score(p), "w" in cols, -min(cols.values()), p)
        for p, cols in groups.items()
        if {"x", "y", "z"} <= set(cols) and score(p) > 0
    ]
    if not usable:
        return None
    best = max(usable)[3]
    return groups[best], best


def _detect_format(names: list[str]) -> str:
    for name in names:
        if name.startswith("motion") or "attitude" in name or "coremotion" in name:
            return "ios"
    return "android"


def _time_column(names: list[str], numeric: list[bool]) -> int | None:
    for wanted in _TIME_NAMES:
        for col, name in enumerate(names):
            if name == wanted and numeric[col]:
                return col
    for col, name in enumerate(names):
        if ("time" in name or "stamp" in name) and numeric[col] and "location" not in name:
            return col
    return None


def read_log(path: str | Path, log_format: str = "auto") -> OrientationLog:
    """Parse an Android rotation-vector or iOS CoreMotion CSV (docs/import.md)."""
    path = Path(path)
    if log_format not in LOG_FORMATS:
        raise CaptureError(
            f"unknown log format {log_format!r}", path, fix="use --log-format auto, android or ios"
        )
    read = _rows(path)
    header = read.header
    has_header = not all(_is_number(c) for c in header if c.strip())
    n_rows = read.rows + (0 if has_header or not any(c.strip() for c in header) else 1)
    if n_rows < 2:
        raise CaptureError(
            f"the orientation log has {n_rows} sample rows; at least 2 are needed",
            path,
            fix="record the sensor for the whole capture",
        )
    # a header longer than every row still names its columns (they read as missing values)
    width = max(read.width, len(header))
    table = read.table(width)
    if not has_header:  # the first row is a sample too
        first = np.full((1, width), np.nan)
        first[0, : len(header)] = [_to_float(c) for c in header]
        table = np.concatenate([first, table])
    short_line = read.short_line if has_header else None

    if has_header:
        raw_names = [c.strip() for c in header] + [""] * max(0, width - len(header))
        names = [_normalise_name(c) for c in raw_names]
        numeric = [bool(np.isfinite(table[:, c]).any()) for c in range(width)]
        t_col = _time_column(names, numeric)
        found = _orientation_columns(names)
        if t_col is None or found is None:
            missing = "a time column" if t_col is None else "quaternion columns x, y, z[, w]"
            raise CaptureError(
                f"cannot find {missing} in the orientation log header "
                f"({', '.join(raw_names[:12])})",
                path,
                fix="name the columns as docs/import.md shows, e.g. timestamp_ns,x,y,z,w",
            )
        cols, prefix = found
        fmt = _detect_format(names) if log_format == "auto" else log_format
        unit = _unit_from_header(raw_names[t_col])
        unit_how = "header"
        time_name = raw_names[t_col]
        layout_cols = [raw_names[cols[a]] for a in "xyzw" if a in cols]
    else:
        if width not in (4, 5):
            raise CaptureError(
                f"a log without a header must have 4 or 5 columns (time, x, y, "
                f"z[, w]); this one has {width}",
                path,
                fix="add a header line naming the columns (timestamp_ns,x,y,z,w)",
            )
        t_col = 0
        cols = {"x": 1, "y": 2, "z": 3} | ({"w": 4} if width == 5 else {})
        fmt = "android" if log_format == "auto" else log_format
        unit, unit_how, time_name = None, "interval", "column 1"
        layout_cols = ["x", "y", "z"] + (["w"] if width == 5 else [])

    times = table[:, t_col]
    vec = np.stack([table[:, cols[a]] for a in "xyz"], axis=1)
    if "w" in cols:
        w = table[:, cols["w"]]
        q = np.column_stack([w, vec])
        norms = np.linalg.norm(q, axis=1)
        good = np.isfinite(times) & np.isfinite(norms) & (np.abs(norms - 1.0) < 0.1)
    else:
        n2 = np.sum(vec * vec, axis=1)
        good = np.isfinite(times) & np.isfinite(n2) & (n2 <= 1.0 + 0.02)
        q = np.column_stack([np.sqrt(np.clip(1.0 - n2, 0.0, None)), vec])
        norms = np.linalg.norm(q, axis=1)
    dropped = int(np.count_nonzero(~good))
    if not good.any():
        what = "unit quaternions" if "w" in cols else "rotation vectors (|x,y,z| <= 1)"
        short = (
            f" (line {short_line} and maybe others have fewer fields than the header)"
            if short_line is not None
            else ""
        )
        raise CaptureError(
            f"no row of the orientation log holds {what} in columns "
            f"{', '.join(layout_cols)}{short}",
            path,
            short_line,
            fix="pass the rotation-vector or attitude log (not accelerometer "
            "or Euler angles); docs/import.md lists the layouts",
        )
    times, q = times[good], q[good] / norms[good, None]
    if unit is None:
        unit = _unit_from_interval(times)
        unit_how = "interval"
    times = times * _UNIT_SECONDS[unit]
    order = np.argsort(times, kind="stable")
    times, q = times[order], q[order]
    keep = np.concatenate([[True], np.diff(times) > 0])
    dropped += int(np.count_nonzero(~keep))
    times, q = times[keep], q[keep]
    if len(times) < 2:
        raise CaptureError(
            "the orientation log has fewer than 2 distinct sample times",
            path,
            fix="check the time column and its unit",
        )
    if fmt == "ios":
        q = quat.multiply(IOS_TO_ENU, q)
    q = quat.make_continuous(quat.normalize(q))
    if dropped:
        log.warning("%s: %d rows without a valid orientation or time were skipped", path, dropped)
    layout = (
        f"{fmt}: time {time_name!r} in {unit} (unit from the {unit_how}), "
        f"{'quaternion' if 'w' in cols else 'rotation vector'} "
        f"{', '.join(layout_cols)}" + (" (CoreMotion north-west-up -> ENU)" if fmt == "ios" else "")
    )
    return OrientationLog(
        path=path,
        format=fmt,
        layout=layout,
        times=times,
        quaternions=q,
        epoch=bool(times[0] > EPOCH_THRESHOLD_S),
        dropped_rows=dropped,
    )


def synchronise(
    orientation_log: OrientationLog,
    times_relative: list,
    times_absolute: list | None,
    *,
    time_offset: float = 0.0,
    mode: str = "auto",
) -> SyncResult:
    """Orientation of each frame: the log at (frame time + ``time_offset``).

    ``relative``: frame seconds since the first frame, against log seconds since the first
    sample. ``epoch``: frame Unix times (photos' EXIF times) against an epoch-based log.
    ``auto``: epoch when the log is epoch-based and the frames have absolute times, unless that
    matches fewer than half of the frames; relative otherwise.
    """
    lg = orientation_log
    if mode not in SYNC_MODES:
        raise CaptureError(
            f"unknown sync mode {mode!r}", lg.path, fix="use --sync auto, relative or epoch"
        )
    has_abs = times_absolute is not None and any(t is not None for t in times_absolute)
    if mode == "epoch" and not (lg.epoch and has_abs):
        why = (
            "the log's clock is not Unix time"
            if not lg.epoch
            else "the frames have no absolute times (EXIF DateTimeOriginal)"
        )
        raise CaptureError(
            f"cannot synchronise by epoch: {why}",
            lg.path,
            fix="use --sync relative with --time-offset",
        )

    def match(clock: str):
        frame_times = times_absolute if clock == "epoch" else times_relative
        base = 0.0 if clock == "epoch" else float(lg.times[0])
        out = []
        for t in frame_times:
            out.append(None if t is None else lg.at(base + float(t) + time_offset))
        return out

    timed = sum(t is not None for t in times_relative)
    clock = (
        "epoch" if (mode == "epoch" or (mode == "auto" and lg.epoch and has_abs)) else "relative"
    )
    result = match(clock)
    if (
        mode == "auto"
        and clock == "epoch"
        and sum(q is not None for q in result) < max(1, timed) / 2
    ):
        log.warning(
            "%s: the photos' EXIF times fall outside the epoch-based log; "
            "synchronising by time since the first frame instead",
            lg.path,
        )
        clock = "relative"
        result = match(clock)
    matched = [i for i, q in enumerate(result) if q is not None]
    if not matched:
        span = (
            (lg.times[0], lg.times[-1]) if clock == "epoch" else (0.0, lg.times[-1] - lg.times[0])
        )
        frame_times = [
            t for t in (times_absolute if clock == "epoch" else times_relative) if t is not None
        ]
        if not frame_times:
            raise CaptureError(
                "no frame has a time to look up in the orientation log",
                lg.path,
                fix="use photos with EXIF DateTimeOriginal, or a video",
            )
        raise CaptureError(
            f"no frame time falls within the log ({clock} clock: log {span[0]:.3f} to "
            f"{span[1]:.3f} s, frames {min(frame_times) + time_offset:.3f} to "
            f"{max(frame_times) + time_offset:.3f} s after --time-offset {time_offset:g})",
            lg.path,
            fix="set --time-offset (seconds added to frame times) or --sync",
        )
    unmatched = [i for i, q in enumerate(result) if q is None]
    if unmatched:
        log.warning(
            "%s: %d of %d frames fall outside the log and get no orientation (frames %s)",
            lg.path,
            len(unmatched),
            len(result),
            unmatched[:20],
        )
    info = lg.describe() | {
        "sync": clock,
        "time_offset": float(time_offset),
        "matched": len(matched),
        "frames": len(result),
    }
    return SyncResult(result, info)
