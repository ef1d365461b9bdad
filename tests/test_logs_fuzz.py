"""Bounded fuzz test of the log readers: mutated copies of real and sample logs never crash, hang or blow up.

Every reader is exercised (DataFlash .bin, tlog, ULog): each case is a seeded mutation (flipped bytes, truncation,
zeroed, duplicated, shuffled or inserted blocks, a zero tail) of a real log in ``../shared/logs`` or a sample in
``logs/`` (or a window of one: its format definitions plus part of the flight, to keep a case short). The cases run
in one child process whose address space is capped (RLIMIT_AS), each under a SIGALRM watchdog, within a total time
budget (the child stops starting cases when it is spent; a minimum number must have run). The only acceptable
outcomes are a QuadflowError (LogReadError...) or Flights that pass validation and stay inside the log's span.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
LOGS = REPO.parent / "shared" / "logs"
SAMPLES = REPO / "logs"
SEED = 20261217
N_CASES = 40
MIN_CASES = 20
CASE_TIMEOUT_S = 10
BUDGET_S = 38.0
"""The child starts no new case after this many seconds (the whole test stays under ~60 s on 2 cores)."""
MEMORY_LIMIT_BYTES = 3 * 1024**3
PEAK_RSS_LIMIT_MB = 1500

_WORKER = r"""
import json, resource, signal, sys, time, traceback
import numpy as np
resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT_, MEM_LIMIT_))
from quadflow.errors import QuadflowError
from quadflow.flight import Flight
from quadflow.sources.logs import read_log

class Hang(Exception):
    pass

def _alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, _alarm)
start = time.monotonic()
for path in sys.argv[1:]:
    if time.monotonic() - start > BUDGET_:
        print(json.dumps({"case": path, "outcome": "skipped"}), flush=True)
        continue
    t0 = time.monotonic()
    signal.alarm(CASE_TIMEOUT_)
    try:
        flights = read_log(path)
        for f in flights:
            Flight(f.t, f.inputs, f.states, f.measurements, f.meta)  # re-validate
            u = f.U
            if not (np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 1.0):
                raise AssertionError(f"inputs outside [0, 1]: {u.min()} .. {u.max()}")
            a, b = f.meta.segment
            if not (b > a and b - a < 1e5):
                raise AssertionError(f"bad segment {f.meta.segment}")
            if f.duration > 2000.0:
                raise AssertionError(f"absurd duration {f.duration}")
            st = f.S
            if np.any(np.isinf(st)):
                raise AssertionError("inf in states")
        out = {"case": path, "outcome": "flights", "n": len(flights)}
    except QuadflowError as e:
        out = {"case": path, "outcome": "error", "type": type(e).__name__, "msg": str(e)[:300]}
        if path.rsplit("/", 1)[-1] not in str(e):
            out["outcome"] = "unnamed"
    except Hang:
        out = {"case": path, "outcome": "hang"}
    except BaseException as e:
        out = {"case": path, "outcome": "crash", "msg": f"{type(e).__name__}: {e}",
               "tb": traceback.format_exc()[-1500:]}
    finally:
        signal.alarm(0)
    out["s"] = round(time.monotonic() - t0, 2)
    out["rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
    print(json.dumps(out), flush=True)
"""

MUTATIONS = ("flip", "flip_head", "truncate", "zero", "duplicate", "shuffle", "insert", "zero_tail")


def _mutate(data: bytes, kind: str, rng: np.random.Generator) -> tuple[bytes, str]:
    b = bytearray(data)
    n = len(b)
    if kind == "truncate":
        cut = int(rng.integers(1, max(n, 2)))
        return bytes(b[:cut]), f"truncate{cut}"
    if kind in ("flip", "flip_head"):
        k = int(rng.integers(1, 1000))
        hi = min(n, 4096) if kind == "flip_head" else n
        for p in rng.integers(0, hi, k):
            b[p] ^= int(rng.integers(1, 256))
        return bytes(b), f"{kind}{k}"
    if kind == "shuffle":
        size = int(rng.integers(512, 8192))
        blocks = [b[i:i + size] for i in range(0, n, size)]
        idx = np.arange(len(blocks))
        sel = rng.choice(len(blocks), size=min(len(blocks), int(rng.integers(2, 12))), replace=False)
        idx[np.sort(sel)] = rng.permutation(sel)
        return b"".join(bytes(blocks[i]) for i in idx), f"shuffle{size}"
    if kind == "zero":
        a = int(rng.integers(0, n))
        ln = int(rng.integers(1, 50000))
        b[a:a + ln] = bytes(len(b[a:a + ln]))
        return bytes(b), f"zero{a}+{ln}"
    if kind == "insert":
        a = int(rng.integers(0, n))
        junk = rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes()
        return bytes(b[:a]) + junk + bytes(b[a:]), f"insert{a}"
    if kind == "zero_tail":
        return bytes(b) + bytes(int(rng.integers(1, 3)) << 20), "zerotail"
    a = int(rng.integers(0, n))
    ln = int(rng.integers(100, 60000))
    return bytes(b[:a]) + bytes(b[a:a + ln]) * 2 + bytes(b[a + ln:]), f"duplicate{a}+{ln}"


def _bases() -> list[tuple[str, str, bytes]]:
    """(name, extension, bytes): real logs and samples small enough to parse quickly, or a head (format
    definitions, parameters) plus a window of the flight."""
    out = []
    for folder, name, head, start, length in [
        (LOGS, "esc_status_log.ulg", 0, 0, None),
        (LOGS, "mav.tlog", 0, 0, None),
        (LOGS, "log171.bin", 150_000, 1_400_000, 300_000),
        (LOGS, "16.BIN", 100_000, 1_000_000, 250_000),
        (LOGS, "dataflash-sample-1.bin", 250_000, 2_000_000, 250_000),
        (LOGS, "2018-09-25 15-36-53.tlog", 0, 900_000, 200_000),
        (SAMPLES, "sample_px4.ulg", 0, 0, None),
        (SAMPLES, "sample_ardupilot.tlog", 40_000, 100_000, 120_000),
        (SAMPLES, "sample_ardupilot.bin", 30_000, 150_000, 200_000),
    ]:
        p = folder / name
        if not p.is_file():
            continue
        data = p.read_bytes()
        if length is not None:
            data = data[:head] + data[start:start + length]
        out.append((name, p.suffix.lower() or ".bin", data))
    return out


@pytest.mark.slow
def test_fuzzed_logs_never_crash_hang_or_blow_up(tmp_path: Path) -> None:
    bases = _bases()
    exts = {ext for _, ext, _ in bases}
    if not {".bin", ".tlog", ".ulg"} <= exts:
        pytest.skip(f"logs of every format needed (have {sorted(exts)} from {LOGS} and {SAMPLES})")
    rng = np.random.default_rng(SEED)
    cases = []
    for i in range(N_CASES):
        name, ext, data = bases[i % len(bases)]
        kind = MUTATIONS[(i // len(bases) + i) % len(MUTATIONS)]
        mutated, how = _mutate(data, kind, rng)
        p = tmp_path / f"case{i:02d}_{Path(name).stem.replace(' ', '_')}_{how}{ext}"
        p.write_bytes(mutated)
        cases.append(str(p))
    code = (_WORKER.replace("MEM_LIMIT_", str(MEMORY_LIMIT_BYTES)).replace("CASE_TIMEOUT_", str(CASE_TIMEOUT_S))
            .replace("BUDGET_", str(BUDGET_S)))
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code, *cases], capture_output=True, text=True,
                          timeout=BUDGET_S + 2 * CASE_TIMEOUT_S + 30, cwd=REPO)
    wall = time.monotonic() - t0
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(results) == len(cases), f"worker died (rc {proc.returncode}): {proc.stderr[-2000:]}"
    ran = [r for r in results if r["outcome"] != "skipped"]
    bad = [r for r in ran if r["outcome"] not in ("flights", "error")]
    assert not bad, json.dumps(bad, indent=1)[:6000]
    assert len(ran) >= MIN_CASES, f"only {len(ran)} cases ran in {BUDGET_S} s: {[r.get('s') for r in ran]}"
    assert max(r["rss_mb"] for r in ran) < PEAK_RSS_LIMIT_MB, max(r["rss_mb"] for r in ran)
    # the fuzzing must reach both outcomes and every format, or it tests nothing
    assert {r["outcome"] for r in ran} == {"flights", "error"}, {r["outcome"] for r in ran}
    assert {Path(r["case"]).suffix for r in ran} == {".bin", ".tlog", ".ulg"}
    print(f"{len(ran)} cases in {wall:.1f} s; slowest {max(r['s'] for r in ran)} s; "
          f"peak RSS {max(r['rss_mb'] for r in ran)} MB")
