"""Bounded fuzz test of the log readers: mutated copies of the real logs never crash or hang.

Each case is a seeded mutation (truncation, flipped bytes, shuffled blocks, zeroed or inserted ranges, splices)
of a real log or a window of one. The cases run in one child process whose address space is capped (RLIMIT_AS),
each under a SIGALRM watchdog; the only acceptable outcomes are a LogReadError or Flights that pass validation.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

LOGS = Path(__file__).resolve().parents[2] / "shared" / "logs"
N_CASES = 48
CASE_TIMEOUT_S = 20
MEMORY_LIMIT_BYTES = 3 * 1024**3
TOTAL_TIMEOUT_S = 240

_WORKER = r"""
import json, resource, signal, sys, traceback
import numpy as np
resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT_, MEM_LIMIT_))
from quadflow.errors import LogReadError
from quadflow.flight import Flight
from quadflow.sources.logs import read_log

class Hang(Exception):
    pass

def _alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, _alarm)
for path in sys.argv[1:]:
    signal.alarm(CASE_TIMEOUT_)
    try:
        flights = read_log(path)
        for f in flights:
            Flight(f.t, f.inputs, f.states, f.measurements, f.meta)  # re-validate
            u = f.U
            if not (np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 1.0):
                raise AssertionError(f"inputs outside [0, 1]: {u.min()} .. {u.max()}")
            if not (f.meta.segment[1] > f.meta.segment[0]):
                raise AssertionError(f"bad segment {f.meta.segment}")
        out = {"case": path, "outcome": "flights", "n": len(flights)}
    except LogReadError as e:
        out = {"case": path, "outcome": "logreaderror", "msg": str(e)[:200]}
    except Hang:
        out = {"case": path, "outcome": "hang"}
    except BaseException as e:
        out = {"case": path, "outcome": "crash", "msg": f"{type(e).__name__}: {e}",
               "tb": traceback.format_exc()[-1500:]}
    finally:
        signal.alarm(0)
    print(json.dumps(out), flush=True)
"""


def _mutate(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    b = bytearray(data)
    kind = rng.choice(["truncate", "flip", "shuffle", "zero", "insert", "duplicate", "flip_head"])
    n = len(b)
    if kind == "truncate":
        cut = int(rng.integers(1, max(n, 2)))
        return bytes(b[:cut]), f"truncate@{cut}"
    if kind in ("flip", "flip_head"):
        k = int(rng.integers(1, 300))
        hi = min(n, 4096) if kind == "flip_head" else n
        pos = rng.integers(0, hi, k)
        for p in pos:
            b[p] ^= int(rng.integers(1, 256))
        return bytes(b), f"{kind}x{k}"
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
        return bytes(b), f"zero@{a}+{ln}"
    if kind == "insert":
        a = int(rng.integers(0, n))
        junk = rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes()
        return bytes(b[:a]) + junk + bytes(b[a:]), f"insert@{a}"
    a = int(rng.integers(0, n))
    ln = int(rng.integers(100, 100000))
    return bytes(b[:a]) + bytes(b[a:a + ln]) * 2 + bytes(b[a + ln:]), f"duplicate@{a}+{ln}"


def _bases() -> list[tuple[str, bytes]]:
    """Real logs small enough to parse quickly, or a head (format definitions) + an airborne window."""
    out = []
    for name, head, start, length in [
        ("mav.tlog", 0, 0, None),
        ("esc_status_log.ulg", 0, 0, None),
        ("log171.bin", 150_000, 1_400_000, 500_000),
        ("16.BIN", 100_000, 1_000_000, 400_000),
        ("dataflash-sample-1.bin", 250_000, 2_000_000, 400_000),
        ("2018-09-25 15-36-53.tlog", 0, 900_000, 300_000),
    ]:
        p = LOGS / name
        if not p.is_file():
            continue
        data = p.read_bytes()
        if length is not None:
            data = data[:head] + data[start:start + length]
        out.append((p.suffix.lower() or ".bin", data))
    return out


@pytest.mark.slow
def test_fuzzed_logs_never_crash_or_hang(tmp_path: Path) -> None:
    bases = _bases()
    if not bases:
        pytest.skip(f"no shared logs in {LOGS}")
    rng = np.random.default_rng(20261213)
    cases = []
    for i in range(N_CASES):
        ext, data = bases[i % len(bases)]
        mutated, how = _mutate(data, rng)
        p = tmp_path / f"case{i:02d}_{how}{ext}"
        p.write_bytes(mutated)
        cases.append(str(p))
    code = _WORKER.replace("MEM_LIMIT_", str(MEMORY_LIMIT_BYTES)).replace("CASE_TIMEOUT_", str(CASE_TIMEOUT_S))
    proc = subprocess.run([sys.executable, "-c", code, *cases], capture_output=True, text=True,
                          timeout=TOTAL_TIMEOUT_S, cwd=Path(__file__).resolve().parents[1])
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(results) == len(cases), f"worker died (rc {proc.returncode}): {proc.stderr[-2000:]}"
    bad = [r for r in results if r["outcome"] not in ("flights", "logreaderror")]
    assert not bad, json.dumps(bad, indent=1)[:6000]
    # the fuzzing must exercise both outcomes, or it tests nothing
    outcomes = {r["outcome"] for r in results}
    assert outcomes == {"flights", "logreaderror"}, outcomes
