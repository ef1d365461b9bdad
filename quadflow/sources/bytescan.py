"""Damaged input: walk a log file's framing record by record (:func:`scan_records` with one
:class:`RecordScanner` per format), skip damaged bytes to the next offset where valid records chain, and hand
the parsers only the valid records (:func:`valid_copy`).

Time and memory are bounded by the valid content, not by the file (a zero-padded tail is not read).
"""
from __future__ import annotations

import contextlib
import mmap
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .rawlog import RawLog

# ---------------------------------------------------------------------------------------------------- damaged files
RESYNC_WINDOW = 1 << 20
"""After damage, the next valid record is searched for in this many bytes [B] before the rest is only sampled."""
TAIL_PROBES = 16
"""Evenly spaced samples of the file beyond the resync window checked for valid records (a zero tail stops)."""
PROBE_BYTES = 64 * 1024


@dataclass
class ByteScan:
    """Where the valid records of a log file lie (see :func:`scan_records`).

    ``spans`` are the byte ranges ``[a, b)`` of unbroken chains of valid records; ``damaged`` the
    ``(offset, length)`` of bytes skipped between them (no valid record could start there); ``lead`` the bytes
    before the first record; ``tail`` ``(offset, length)`` of an end of the file in which no valid record was
    found within :data:`RESYNC_WINDOW` bytes nor in :data:`TAIL_PROBES` samples of the rest (zero padding, a
    wiped card): not read; ``partial`` the bytes of a last record that runs past the end of the file.
    """

    size: int
    spans: list[tuple[int, int]] = field(default_factory=list)
    damaged: list[tuple[int, int]] = field(default_factory=list)
    lead: int = 0
    tail: tuple[int, int] | None = None
    tail_zero: bool = False
    partial: int = 0
    records: int = 0
    unit: str = "record"

    @property
    def clean(self) -> bool:
        """True when the valid records are the whole file, in one chain (no copy needed)."""
        return (len(self.spans) == 1 and self.spans[0] == (0, self.size)) or (self.size == 0)

    @property
    def damaged_bytes(self) -> int:
        return sum(n for _, n in self.damaged)

    @property
    def valid_bytes(self) -> int:
        return sum(b - a for a, b in self.spans)

    def summary(self) -> dict[str, Any]:
        """JSON-ready facts for ``Flight.meta.extra["damage"]``."""
        return {"file_bytes": self.size, "valid_bytes": self.valid_bytes, "records": self.records,
                "damaged_spans": len(self.damaged), "damaged_bytes": self.damaged_bytes,
                "first_damage_offset": self.damaged[0][0] if self.damaged else None,
                "leading_bytes_skipped": self.lead, "tail_offset": self.tail[0] if self.tail else None,
                "tail_bytes_not_read": self.tail[1] if self.tail else 0, "partial_last_record_bytes": self.partial}

    def problems(self) -> list[str]:
        """What was skipped, in words (for ``raw.problems``: ``info`` prints them, Flight notes carry them)."""
        out = []
        if self.lead:
            out.append(f"{self.lead} byte(s) before the first valid {self.unit} skipped")
        if self.damaged:
            off = ", ".join(f"{o:,}" for o, _ in self.damaged[:3]) + (", ..." if len(self.damaged) > 3 else "")
            mean = self.valid_bytes / max(self.records, 1)
            out.append(f"damaged data: {self.damaged_bytes:,} byte(s) in {len(self.damaged)} span(s) skipped (at byte "
                       f"{off}; about {max(1, round(self.damaged_bytes / max(mean, 1.0))):,} {self.unit}(s) lost); "
                       f"reading resumed at the next valid {self.unit} each time")
        if self.tail and not self.tail_zero:
            out.append(f"the last {self.tail[1]:,} byte(s) of the file (from byte {self.tail[0]:,}) hold no valid "
                       f"{self.unit}: not read")
        return out

    def notes(self) -> list[str]:
        out = []
        if self.tail and self.tail_zero:
            out.append(f"the file ends with {self.tail[1]:,} byte(s) of zeros (from byte {self.tail[0]:,}; padding "
                       "or a wiped end): not read")
        if self.partial:
            out.append(f"the file ends inside a {self.unit} ({self.partial} byte(s) of an incomplete last "
                       f"{self.unit}): cut while being written or copied")
        return out


class RecordScanner:
    """The framing of one log format, for :func:`scan_records` (subclasses: DataFlash, tlog, ULog, text).

    ``run(data, pos)`` walks valid records from ``pos`` (registering formats as it goes) and returns
    ``(stop, n, why)`` with ``why`` "eof", "partial" (a record runs past the end) or "damage";
    ``peek(data, pos)`` is the end of the valid record at ``pos`` or None, without side effects;
    ``find(data, pos, end)`` the first offset in ``[pos, end)`` where a record might start, or -1.
    """

    chain = 2
    unit = "record"

    def run(self, data: Any, pos: int) -> tuple[int, int, str]:  # pragma: no cover - interface
        raise NotImplementedError

    def peek(self, data: Any, pos: int) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def find(self, data: Any, pos: int, end: int) -> int:  # pragma: no cover - interface
        raise NotImplementedError

    def chains(self, data: Any, pos: int) -> bool:
        """``chain`` valid records in a row start at ``pos`` (or valid records up to the end of the file)."""
        size = len(data)
        for _ in range(self.chain):
            if pos == size:
                return True
            end = self.peek(data, pos)
            if end is None:
                return False
            pos = end
        return True


def _next_valid(data: Any, pos: int, sc: RecordScanner) -> int | None:
    """The first offset >= ``pos`` where a chain of valid records starts: searched in :data:`RESYNC_WINDOW` bytes,
    then in :data:`TAIL_PROBES` evenly spaced samples of the rest; None when neither finds one."""
    size = len(data)

    def search(a: int, b: int) -> int | None:
        while a < b:
            q = sc.find(data, a, b)
            if q < 0:
                return None
            if sc.chains(data, q):
                return q
            a = q + 1
        return None

    limit = min(size, pos + RESYNC_WINDOW)
    q = search(pos, limit)
    if q is not None or limit >= size:
        return q
    rest = size - limit
    for k in range(TAIL_PROBES + 1):
        a = limit + (rest * k) // (TAIL_PROBES + 1) if k < TAIL_PROBES else max(limit, size - PROBE_BYTES)
        q = search(a, min(size, a + PROBE_BYTES))
        if q is not None:
            return q
    return None


def _looks_zero(data: Any, pos: int) -> bool:
    """Whether the file from ``pos`` is zeros: its first :data:`RESYNC_WINDOW` bytes and :data:`TAIL_PROBES`
    samples of 4 kB of the rest."""
    size = len(data)
    first = data[pos:min(size, pos + RESYNC_WINDOW)]
    if first.count(0) != len(first):
        return False
    rest0 = pos + len(first)
    for k in range(TAIL_PROBES + 1):
        a = rest0 + ((size - rest0) * k) // TAIL_PROBES
        chunk = data[max(rest0, min(a, size - 4096)):min(size, a + 4096)]
        if chunk.count(0) != len(chunk):
            return False
    return True


def scan_records(data: Any, start: int, sc: RecordScanner) -> ByteScan:
    """Walk the records of ``data`` (bytes or an mmap) from ``start`` and resynchronise after damage.

    Time and memory are bounded by the valid content: damage is skipped by searching for the next offset where
    ``sc.chain`` valid records follow each other, at most :data:`RESYNC_WINDOW` bytes ahead and then in
    :data:`TAIL_PROBES` samples of the rest of the file; when neither finds a record the rest is the tail.
    """
    size = len(data)
    scan = ByteScan(size=size, lead=start, unit=sc.unit)
    pos = span0 = start
    while pos < size:
        stop, n, why = sc.run(data, pos)
        scan.records += n
        pos = stop
        if why == "eof" or pos >= size:
            break
        if why == "partial":
            # a last record cut by the end of the file, or damage that looks like one: resynchronise if there
            # is a valid record further on, else it is the end
            nxt = _next_valid(data, pos + 1, sc)
            if nxt is None:
                scan.partial = size - pos
                break
        else:
            nxt = _next_valid(data, pos + 1, sc)
        if pos > span0:
            scan.spans.append((span0, pos))
        if nxt is None:
            scan.tail = (pos, size - pos)
            scan.tail_zero = _looks_zero(data, pos)
            span0 = pos = size
            break
        scan.damaged.append((pos, nxt - pos))
        pos = span0 = nxt
    end = min(pos, size) if not scan.partial else size - scan.partial
    if end > span0:
        scan.spans.append((span0, end))
    return scan


@contextlib.contextmanager
def valid_copy(path: str | os.PathLike[str], scan: ByteScan, prefix: bytes = b"") -> Iterator[str]:
    """The path of a file holding only the valid records of ``path`` (``prefix`` first): ``path`` itself when the
    scan found nothing to drop, else a temporary copy of the valid spans (removed afterwards)."""
    if scan.clean and not prefix:
        yield str(path)
        return
    fd, tmp = tempfile.mkstemp(prefix="quadflow-valid-", suffix=Path(path).suffix)
    try:
        with os.fdopen(fd, "wb") as out, open(path, "rb") as src:
            out.write(prefix)
            for a, b in scan.spans:
                src.seek(a)
                left = b - a
                while left > 0:
                    chunk = src.read(min(left, 1 << 20))
                    if not chunk:
                        break
                    out.write(chunk)
                    left -= len(chunk)
        yield tmp
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


@contextlib.contextmanager
def mapped(path: str | os.PathLike[str]) -> Iterator[Any]:
    """A read-only mmap of ``path`` (b"" for an empty file): the scanners read it without loading the file."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            yield b""
            return
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield mm
        finally:
            mm.close()


def note_scan(raw: RawLog, scan: ByteScan) -> None:
    """Record what the framing scan skipped: problems (info prints them, Flight notes carry them), notes and
    ``extra["damage"]``."""
    raw.problems.extend(scan.problems())
    raw.notes.extend(scan.notes())
    if not scan.clean:
        raw.extra["damage"] = scan.summary()
