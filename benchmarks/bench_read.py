"""Read speed of the log readers on the real logs in ../shared/logs.

For each log: wall-clock seconds of ``read_log`` (parse + normalise into Flights; best and median of
``--repeat`` runs, single process, one thread) and MB/s. Writes ``benchmarks/results/read.json`` (atomically)
and prints a table. Target (issue): log171.bin (3 MB) in < 3 s on one core. The load average is recorded:
the development machine is shared, so numbers are upper bounds.

Usage: ``python benchmarks/bench_read.py [--repeat 3] [--out benchmarks/results/read.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.sources.logs import detect_kind, read_log  # noqa: E402

LOGS = REPO.parent / "shared" / "logs"
TARGET = {"log171.bin": 3.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "read.json")
    ap.add_argument("--logs", type=Path, default=LOGS)
    args = ap.parse_args(argv)
    suffixes = (".bin", ".tlog", ".ulg", ".log")
    files = sorted(p for p in args.logs.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        print(f"no logs in {args.logs}", file=sys.stderr)
        return 1
    rows = []
    load_before = os.getloadavg()
    for p in files:
        times, segs, n = [], 0, 0
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            flights = read_log(p)
            times.append(time.perf_counter() - t0)
            segs, n = len(flights), sum(f.n for f in flights)
        mb = p.stat().st_size / 1e6
        best = min(times)
        row = {"file": p.name, "kind": detect_kind(p), "size_MB": round(mb, 3), "best_s": round(best, 3),
               "median_s": round(statistics.median(times), 3), "MB_per_s": round(mb / best, 2),
               "segments": segs, "samples": n, "repeats": len(times)}
        if p.name in TARGET:
            row["target_s"] = TARGET[p.name]
            row["meets_target"] = best < TARGET[p.name]
        rows.append(row)
        print(f"{p.name:28s} {row['kind']:14s} {mb:6.2f} MB  best {best:6.3f} s  median {row['median_s']:6.3f} s  "
              f"{row['MB_per_s']:6.2f} MB/s  {segs} segment(s)")
    result = {
        "benchmark": "read_log: parse + normalise into Flights",
        "python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "note": "shared development machine (2 cores, several engineers): timings are upper bounds",
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": rows,
    }
    atomic_write_text(args.out, json.dumps(result, indent=1))
    print(f"load average {result['load_average_before']} -> {result['load_average_after']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
