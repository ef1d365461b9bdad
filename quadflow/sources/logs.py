"""Public entry points for flight logs: detect the format, inspect, read airborne segments into Flights.

- :func:`detect_kind` tells the format from the file's *content* (the extension is not trusted):
  ULog header ``ULog\\x01\\x12\\x35``; DataFlash binary records start ``0xA3 0x95`` (the first one a FMT, id 128,
  found within the first 4 kB if the file starts with garbage);
  DataFlash text lines start ``FMT,``; a tlog is a sequence of (8-byte big-endian microsecond timestamp,
  MAVLink v1 ``0xFE`` / v2 ``0xFD`` frame) records (from the start, or three in a row within the first 4 kB for a
  tlog cut at an arbitrary byte).
- :func:`inspect_log` -> :class:`LogInfo`: what is in a log, without building Flights.
- :func:`read_log` -> one :class:`~quadflow.flight.Flight` per airborne segment, in the model convention
  (conversions: :mod:`quadflow.sources.convert`).
- :func:`format_info` (``quadflow info``) and :func:`ingest` (``quadflow ingest``) for the CLI.

Anything but a regular file (a named pipe, a device, a socket, a folder, a symbolic-link loop) is refused before
it is opened (:func:`check_regular_file`). Damaged files are read as far as their valid records go (see
:mod:`quadflow.sources.convert`, "Damaged input"): what was skipped is listed by ``info`` and in the Flight's
notes. Every failure is a :class:`~quadflow.errors.LogReadError` naming the file, what was looked for and what was
found.
"""

from __future__ import annotations

import contextlib
import errno
import io
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError, FlightError, LogReadError
from ..flight import Flight, autopilot_text
from ..params import RotorLayout, get_layout
from .airborne import airborne_pieces
from .convert import build_flights, hover_summary, segment_references, truncated
from .rawlog import RawLog, invalid_channels

KINDS = ("tlog", "dataflash_bin", "dataflash_log", "ulog")
ULOG_MAGIC = b"ULog\x01\x12\x35"
DEFAULT_MIN_SEGMENT = 5.0
"""Shortest airborne segment kept [s]."""


# ---------------------------------------------------------------------------------------------------- detection
def check_regular_file(path: str | os.PathLike[str]) -> Path:
    """``path`` as a Path if it names an existing regular file (a symbolic link to one is fine); else LogReadError.

    Checked with ``stat`` before anything opens the file: a named pipe (FIFO), a device or a socket could block a
    reader forever or never end, so they are refused, and so are folders. The message says what the path is: a
    missing file, a dangling link, a symbolic-link loop, a path through a non-folder, a permission problem.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ConfigError(f"a log path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise LogReadError(p, "is a symbolic-link loop (too many levels of symbolic links): no file to read") \
                from None
        if e.errno == errno.ENOENT:
            if os.path.islink(p):
                try:
                    target = os.readlink(p)
                except OSError:
                    target = "?"
                raise LogReadError(p, f"is a dangling symbolic link (to {target!r}, which does not exist)") from None
            raise LogReadError(p, "no such file") from None
        if e.errno == errno.ENOTDIR:
            raise LogReadError(p, "no such file (a component of the path is a file, not a folder)") from None
        if e.errno == errno.EACCES:
            raise LogReadError(p, "permission denied (cannot look at the file)") from None
        raise LogReadError(p, f"cannot be examined ({e.strerror or e})") from None
    mode = st.st_mode
    if stat.S_ISREG(mode):
        return p
    what = ("a folder: give one log file (for every log in a folder: quadflow batch FOLDER -o DIR)"
            if stat.S_ISDIR(mode) else
            "a named pipe (FIFO), not a regular file: refused, reading it could wait forever" if stat.S_ISFIFO(mode)
            else "a character device, not a regular file: refused" if stat.S_ISCHR(mode) else
            "a block device, not a regular file: refused" if stat.S_ISBLK(mode) else
            "a socket, not a regular file: refused" if stat.S_ISSOCK(mode) else "not a regular file: refused")
    raise LogReadError(p, f"is {what}")


def read_head(p: Path, n: int) -> bytes:
    """The first ``n`` bytes of the regular file ``p``, opened without blocking (in case it was replaced by a
    pipe since :func:`check_regular_file`: then refused too)."""
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise LogReadError(p, f"cannot be read ({e.strerror or e})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise LogReadError(p, "is not a regular file (it changed while being opened): refused")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            return fh.read(n)
    except OSError as e:
        raise LogReadError(p, f"cannot be read ({e.strerror or e})") from None
    finally:
        os.close(fd)


def _tlog_frames_ok(head: bytes) -> int:
    """How many consecutive (timestamp, MAVLink frame) records parse from the start of ``head``."""
    pos, n = 0, 0
    while pos + 8 + 8 <= len(head) and n < 4:
        stx = head[pos + 8]
        if stx == 0xFE:
            ln = 8 + 6 + head[pos + 9] + 2
        elif stx == 0xFD:
            plen, incompat = head[pos + 9], head[pos + 10]
            ln = 8 + 10 + plen + 2 + (13 if incompat & 0x01 else 0)
        else:
            break
        n += 1
        pos += ln
    return n


def detect_kind(path: str | os.PathLike[str]) -> str:
    """The log format of ``path`` from its content: "tlog", "dataflash_bin", "dataflash_log" or "ulog".

    Raises LogReadError when the file is missing, empty or none of the four signatures matches.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ConfigError(f"a log path must be a str or os.PathLike, got {type(path).__name__}")
    p = check_regular_file(path)
    head = read_head(p, 4096)
    checked = ("ULog header 'ULog\\x01\\x12\\x35'", "DataFlash binary record 0xA3 0x95",
               "DataFlash text line 'FMT, ...'", "tlog record (8-byte timestamp + MAVLink 0xFE/0xFD frame)")
    if not head:
        raise LogReadError(p, "file is empty", looked_for=checked)
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head[:2] == b"\xa3\x95":
        return "dataflash_bin"
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text[:4] == b"FMT," or text[:5] == b"FMT, ":
        return "dataflash_log"
    nframes = _tlog_frames_ok(head)
    if nframes >= 2 or (nframes == 1 and len(head) < 300):
        return "tlog"
    if b"\xa3\x95\x80" in head:  # DataFlash with leading garbage: a FMT record (id 128) in the first 4 kB
        return "dataflash_bin"
    # a tlog cut at an arbitrary byte: three consecutive records somewhere in the first 4 kB
    for off in range(1, max(len(head) - 300, 1)):
        if head[off + 8:off + 9] in (b"\xfe", b"\xfd") and _tlog_frames_ok(head[off:]) >= 3:
            return "tlog"
    raise LogReadError(p, f"unknown log format (first bytes {head[:12].hex(' ')})", looked_for=checked)


# ---------------------------------------------------------------------------------------------------- reading
def _extract(path: Path, kind: str) -> RawLog:
    if kind == "ulog":
        from .ulog import read_ulog

        return read_ulog(path)
    if kind == "tlog":
        from .tlog import read_tlog

        return read_tlog(path)
    from .dataflash import read_dataflash

    return read_dataflash(path, kind)


class _ParserChatter(io.TextIOBase):
    """Collects what pymavlink/pyulog print about corrupt records (they print instead of raising)."""

    def __init__(self) -> None:
        self.lines = 0
        self.first: list[str] = []

    def write(self, s: str) -> int:
        for line in s.splitlines():
            if line.strip():
                self.lines += 1
                if len(self.first) < 3:
                    self.first.append(line.strip()[:120])
        return len(s)


def _raw(path: str | os.PathLike[str]) -> RawLog:
    p = Path(path)
    kind = detect_kind(p)
    chatter = _ParserChatter()
    try:
        # pymavlink and pyulog print (instead of raising or warning) about records they cannot use; the only hook
        # for that is the standard library's redirect of sys.stdout/sys.stderr, for the duration of this one parse
        # (Python-level only: file descriptors are untouched). Their compiled DataFlash indexer writes to C stderr
        # only on a bad header or an unknown message type, which cannot reach it: the byte scan
        # (quadflow.sources.bytescan) hands the parsers only chained records of FMT-defined types
        # (tests/test_logs_hostile.py checks that a damaged log leaves file descriptor 2 silent).
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            raw = _extract(p, kind)
        raw.sanitize()
        if chatter.lines:
            raw.problems.append(f"the parser reported {chatter.lines} damaged or unknown record(s), e.g. "
                                + "; ".join(repr(x) for x in chatter.first))
        return raw
    except (LogReadError, ConfigError):
        raise
    except MemoryError:
        raise LogReadError(p, f"ran out of memory while parsing it as {kind}") from None
    except Exception as e:  # a parser bug on corrupt input must not escape as a bare traceback
        raise LogReadError(p, f"could not be parsed as {kind} ({type(e).__name__}: {e})") from None


def read_log(path: str | os.PathLike[str], *, rate: float | None = None, min_segment: float = DEFAULT_MIN_SEGMENT,
             layout: RotorLayout | str | None = None, thrust_curve: Any = None, gap_factor: float = 5.0,
             idle_margin: float = 0.15) -> list[Flight]:
    """Read a flight log into one Flight per airborne segment.

    Parameters
    ----------
    path
        A .tlog, DataFlash .bin/.log or PX4 .ulg file (format told from the content).
    rate
        Grid rate [Hz]; default: the faster of the attitude and motor-output rates, rounded to a round number.
    min_segment
        Shortest airborne segment kept [s].
    layout
        Rotor layout (object or preset name) overriding the one derived from the log's frame parameters.
    thrust_curve
        None / "log" (the log's own thrust model), "pwm" (u = throttle fraction), a float (expo override) or
        a dict of :class:`~quadflow.sources.rawlog.ThrustCurve` fields.
    gap_factor
        A channel with no sample for more than this many of its own median periods has a gap (meta.gaps).
    idle_margin
        Airborne needs the mean throttle of motors 1-4 above this fraction of the spin range.

    Returns
    -------
    list[Flight]
        In time order; ``meta.mission`` is "segment 1", "segment 2", ...; ``meta.segment`` the span on the
        log's clock [s].
    """
    if isinstance(layout, str):
        layout = get_layout(layout)
    if layout is not None and not isinstance(layout, RotorLayout):
        raise ConfigError(f"layout must be a RotorLayout or a preset name, got {type(layout).__name__}")
    if not (isinstance(gap_factor, (int, float)) and gap_factor > 1):
        raise ConfigError(f"gap_factor must be a number > 1, got {gap_factor!r}")
    if not (isinstance(idle_margin, (int, float)) and 0 <= idle_margin < 1):
        raise ConfigError(f"idle_margin must lie in [0, 1), got {idle_margin!r}")
    raw = _raw(path)
    try:
        return build_flights(raw, rate=rate, min_segment=min_segment, layout=layout, thrust_curve=thrust_curve,
                             gap_factor=gap_factor, idle_margin=idle_margin)
    except (LogReadError, ConfigError):
        raise
    except FlightError as e:
        raise LogReadError(raw.path, f"the data do not make a valid Flight ({e})") from None
    except MemoryError:
        raise LogReadError(raw.path, "ran out of memory while resampling") from None
    except Exception as e:
        raise LogReadError(raw.path, f"could not be converted ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------------------------------------------- inspect
@dataclass(frozen=True)
class LogInfo:
    """What a log holds (see :func:`inspect_log`).

    ``messages`` maps message type / topic to ``(count, median rate [Hz])`` (rate NaN where the reader skipped
    that type); ``segments`` are ``(t0, t1, duration)`` [s, log clock]; ``references`` are the autopilot's
    hover estimates as thrust fractions plus per-segment medians of logged estimates and, under
    ``"segmentN"``, what the data imply (mean thrust fraction, throttle, command u).
    """

    path: str
    kind: str
    autopilot: str
    firmware: str
    board: str
    vehicle_type: str
    frame: str
    layout: str
    messages: dict[str, tuple[int, float]]
    duration: float
    t_start: float
    t_end: float
    segments: tuple[tuple[float, float, float], ...]
    motor_output_rate: float
    attitude_rate: float
    params: dict[str, float]
    references: dict[str, Any]
    thrust_curve: dict[str, Any]
    notes: tuple[str, ...] = ()
    problems: tuple[str, ...] = field(default=())


PARAMS_OF_INTEREST = ("FRAME", "FRAME_CLASS", "FRAME_TYPE", "MOT_PWM_MIN", "MOT_PWM_MAX", "RC3_MIN", "RC3_MAX",
                      "MOT_SPIN_ARM", "MOT_SPIN_MIN", "MOT_SPIN_MAX", "MOT_THST_EXPO", "MOT_THST_MAX",
                      "MOT_THST_HOVER", "MOT_HOVER_LEARN", "MOT_BAT_VOLT_MAX", "MOT_BAT_VOLT_MIN",
                      "MOT_THST_BAT_MAX", "MOT_THST_BAT_MIN", "THR_MIN", "THR_MID", "TRIM_THROTTLE",
                      "SERVO1_FUNCTION", "SERVO2_FUNCTION", "SERVO3_FUNCTION", "SERVO4_FUNCTION", "MAV_TYPE",
                      "SYS_AUTOSTART", "PWM_MAIN_MIN", "PWM_MAIN_MAX", "THR_MDL_FAC", "MPC_THR_HOVER",
                      "UAVCAN_ENABLE", "CA_ROTOR_COUNT", "BATT_MONITOR")


def inspect_log(path: str | os.PathLike[str], *, min_segment: float = DEFAULT_MIN_SEGMENT,
                idle_margin: float = 0.15) -> LogInfo:
    """Describe a log: format, firmware, vehicle, messages and rates, airborne segments, references, problems.

    Raises LogReadError only when the file cannot be read at all; a log without motor outputs or of a
    non-quadrotor is described, with the reason in ``problems``.
    """
    raw = _raw(path)
    problems = list(raw.problems)
    notes = list(raw.notes)
    segs: list[tuple[float, float, float]] = []
    refs: dict[str, Any] = dict(raw.references)
    mot = raw.series.get("motors")
    att = raw.series.get("att")
    if raw.is_quad is False:
        problems.append(f"not a quadrotor: {raw.vehicle_type}")
    if mot is None or mot.n < 2:
        problems.append(f"no motor outputs (looked for {', '.join(raw.motor_looked_for)})")
    else:
        try:
            pieces, ground_notes = airborne_pieces(raw, min_segment=min_segment, idle_margin=idle_margin)
            seen: set[int] = set()
            for i, (a, b, sg) in enumerate(pieces, start=1):
                segs.append((a, b, b - a))
                refs[f"segment{i}"] = {**{k: v for k, v in segment_references(raw, (a, b)).items()
                                          if k not in raw.references}, **hover_summary(raw, (a, b))}
                for names_bad, why, secs in invalid_channels(raw, (a, b)):
                    notes.append(f"segment {i}: states {'/'.join(names_bad)} missing (invalid for {secs:.1f} s of "
                                 f"{b - a:.1f} s: {why})")
                if id(sg) not in seen:
                    seen.add(id(sg))
                    notes += [f"segment {i}: {n}" for n in sg.notes()]
                    if truncated(raw, sg):
                        problems.append(f"the file is truncated: it ends inside a record while the vehicle is "
                                        f"airborne (segment {i} runs to the last sample; the flight's end is missing)")
            notes += ground_notes
            if not pieces:
                problems.append(f"no airborne segment of at least {min_segment} s"
                                + (f" ({'; '.join(ground_notes)})" if ground_notes else ""))
        except LogReadError as e:
            problems.append(e.problem)
    if raw.layout is None and raw.is_quad:
        problems.append("rotor layout unknown: pass layout= to read_log")
    dur = raw.t_end - raw.t_start if math.isfinite(raw.t_end - raw.t_start) else math.nan
    return LogInfo(
        path=str(raw.path), kind=raw.kind, autopilot=raw.autopilot, firmware=raw.firmware, board=raw.board,
        vehicle_type=raw.vehicle_type, frame=raw.frame, layout=raw.layout.name if raw.layout else "",
        messages=dict(sorted(raw.messages.items())), duration=float(dur), t_start=float(raw.t_start),
        t_end=float(raw.t_end), segments=tuple(segs),
        motor_output_rate=float(mot.median_rate()) if mot is not None else 0.0,
        attitude_rate=float(att.median_rate()) if att is not None else 0.0,
        params={k: raw.params[k] for k in PARAMS_OF_INTEREST if k in raw.params},
        references=refs, thrust_curve=raw.thrust_curve.describe() if raw.thrust_curve else {},
        notes=tuple(notes), problems=tuple(problems))


def format_info(info: LogInfo) -> str:
    """A human-readable multi-line summary of a :class:`LogInfo` (``quadflow info``)."""
    lines = [f"{info.path}", f"  format      {info.kind}",
             f"  autopilot   {autopilot_text(info.autopilot, info.firmware)}".rstrip()]
    if info.board:
        lines.append(f"  board       {info.board}")
    lines += [f"  vehicle     {info.vehicle_type}; {info.frame}; layout {info.layout or '?'}",
              f"  duration    {info.duration:.1f} s (log clock {info.t_start:.1f} .. {info.t_end:.1f} s)",
              f"  rates       motor outputs {info.motor_output_rate:.3g} Hz, attitude {info.attitude_rate:.3g} Hz"]
    lines.append(f"  segments    {len(info.segments)} airborne, "
                 f"{sum(s[2] for s in info.segments):.1f} s in total")
    for i, (a, b, d) in enumerate(info.segments, start=1):
        h = info.references.get(f"segment{i}", {})
        extra = ""
        if "thrust_fraction_mean" in h:
            extra = f"  mean thrust fraction {h['thrust_fraction_mean']:.3f}, mean u {h['u_mean']:.3f}"
        lines.append(f"    {i}: {a:9.2f} .. {b:9.2f} s  ({d:6.1f} s){extra}")
    static = {k: v for k, v in info.references.items() if not k.startswith("segment")}
    if static:
        lines.append("  references  " + ", ".join(f"{k}={v:.3f}" for k, v in static.items()))
    for i in range(1, len(info.segments) + 1):
        h = {k: v for k, v in info.references.get(f"segment{i}", {}).items() if k.endswith("_median")}
        if h:
            lines.append(f"    segment {i}: " + ", ".join(f"{k}={v:.3f}" for k, v in h.items()))
    if info.thrust_curve:
        tc = info.thrust_curve
        lines.append(f"  thrust      {tc['kind']}: out {tc['out_min']:g}..{tc['out_max']:g}, spin "
                     f"{tc['spin_min']:.2f}..{tc['spin_max']:.2f}, expo {tc['expo']:.2f}, battery compensation "
                     f"{'on' if tc['battery_compensation'] else 'off'}")
    if info.params:
        lines.append("  params      " + ", ".join(f"{k}={v:g}" for k, v in info.params.items()))
    lines.append(f"  messages    {len(info.messages)} types")
    dur = info.duration if math.isfinite(info.duration) and info.duration > 0 else math.nan
    for k, (n, r) in info.messages.items():
        if math.isfinite(r):
            lines.append(f"    {k:28s} {n:7d}  {r:8.3g} Hz")
        elif math.isfinite(dur):  # a type the reader skipped: only its count is known
            lines.append(f"    {k:28s} {n:7d} ~{n / dur:8.3g} Hz (mean over the log)")
        else:
            lines.append(f"    {k:28s} {n:7d}         -")
    for note in info.notes:
        lines.append(f"  note: {note}")
    for pr in info.problems:
        lines.append(f"  PROBLEM: {pr}")
    return "\n".join(lines)


def reading_notes(flight: Flight) -> list[str]:
    """What a report on ``flight`` must say about how it was read from its log: damage skipped, truncation, the
    take-off and landing found, channels missing because the estimator marked them invalid ([] for a flight
    that does not come from a log)."""
    found = flight.meta.extra.get("log_findings") if isinstance(flight.meta.extra, dict) else None
    return [str(x) for x in found] if isinstance(found, list) else []


def ingest(path: str | os.PathLike[str], out_dir: str | os.PathLike[str], *, force: bool = False,
           **read_options: Any) -> list[Path]:
    """Read ``path`` and write each airborne segment as ``<name>_seg<N>.flight.npz`` into ``out_dir``.

    ``<name>`` is the file name with its extension, dots and other characters outside ``[A-Za-z0-9_-]`` turned
    into ``_`` (``a.bin`` -> ``a_bin_seg1.flight.npz``, ``a.tlog`` -> ``a_tlog_seg1.flight.npz``), so logs that
    differ only in their extension do not overwrite each other. ``read_options`` go to :func:`read_log`. Files
    are written atomically (Flight.save); a name that this call has already written is refused (ConfigError)
    rather than overwritten, and so is, before anything is written, an existing file that is not a quadflow
    Flight file (QuadflowError) unless ``force``. Returns the paths.
    """
    flights = read_log(path, **read_options)
    out = Path(out_dir)
    stem = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(path).name) or "log"
    paths: list[Path] = []
    for i in range(1, len(flights) + 1):
        target = out / f"{stem}_seg{i}.flight.npz"
        if target in paths:
            raise ConfigError(f"ingest({str(path)!r}): {target} was already written by this call; refusing to "
                              "overwrite it")
        paths.append(target)
    from .._atomic import check_file_replaceable

    for target in paths:  # all checked before any is written
        check_file_replaceable(target, force=force)
    return [f.save(target) for f, target in zip(flights, paths, strict=True)]


__all__ = ["DEFAULT_MIN_SEGMENT", "KINDS", "LogInfo", "check_regular_file", "detect_kind", "format_info", "ingest",
           "inspect_log", "read_head", "read_log", "reading_notes"]

