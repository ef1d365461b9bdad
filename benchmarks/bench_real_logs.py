"""Real logs: identify every airborne segment of the logs in ../shared/logs with each method that applies.

For each segment: duration, rate, each method's status, the five groups (value, relative std, status) and the
hover thrust fraction implied by the identified b/m (``u_h^2 = g / (4 b/m)``) against the autopilot's own
estimates kept by the reader (MOT_THST_HOVER, CTUN.ThH / ThO / ThrOut, THR_MID, TRIM_THROTTLE, VFR_HUD
throttle, MPC_THR_HOVER). Segments shorter than ``--min-duration`` or slower than ``--min-rate`` are listed with
the reason and not identified: a 1-4 Hz telemetry log cannot show rotational dynamics.

Run: ``python benchmarks/bench_real_logs.py [--methods lsq,ekf,pinn] [--out benchmarks/results/real_logs.json]``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.errors import QuadflowError  # noqa: E402
from quadflow.identify import fit  # noqa: E402
from quadflow.params import GROUP_NAMES  # noqa: E402
from quadflow.sources.logs import read_log  # noqa: E402

LOGS = ROOT.parent / "shared" / "logs"


def _group_row(r) -> dict:
    out = {}
    for g in GROUP_NAMES:
        e = r.groups[g]
        out[g] = {"value": e.value, "rel_std": (e.std / abs(e.value)) if e.value and e.std is not None else None,
                  "status": e.status}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="lsq,ekf,pinn")
    ap.add_argument("--min-rate", type=float, default=10.0, help="slowest grid rate [Hz] worth identifying")
    ap.add_argument("--min-duration", type=float, default=5.0)
    ap.add_argument("--max-duration", type=float, default=60.0,
                    help="identify at most this many seconds of each segment (its first part)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "real_logs.json"))
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    rows = []
    for path in sorted(LOGS.iterdir()):
        if path.suffix.lower() not in (".bin", ".tlog", ".ulg", ".log"):
            continue
        t0 = time.perf_counter()
        try:
            flights = read_log(path)
        except QuadflowError as e:
            rows.append({"log": path.name, "error": str(e)})
            continue
        read_s = time.perf_counter() - t0
        for i, f in enumerate(flights):
            row = {"log": path.name, "segment": i + 1, "duration_s": f.duration, "rate_hz": f.meta.sample_rate,
                   "read_s": read_s, "references": dict(f.meta.references), "methods": {}}
            if f.meta.sample_rate < args.min_rate or f.duration < args.min_duration:
                row["skipped"] = (f"{f.meta.sample_rate:g} Hz, {f.duration:.1f} s: below {args.min_rate:g} Hz or "
                                  f"{args.min_duration:g} s, rotational dynamics not observable")
                rows.append(row)
                continue
            if f.duration > args.max_duration:
                f = f.slice(0.0, args.max_duration)
                row["identified_s"] = f.duration
            for m in methods:
                t1 = time.perf_counter()
                try:
                    r = fit(f, m, known={})
                except QuadflowError as e:
                    row["methods"][m] = {"error": str(e)}
                    continue
                hov = r.derived.get("hover_thrust")
                row["methods"][m] = {
                    "status": r.status, "message": r.message[:300], "seconds": time.perf_counter() - t1,
                    "groups": _group_row(r),
                    "hover_thrust": None if hov is None else hov.value,
                    "hover_vs_refs": None if hov is None or hov.value is None else
                    {k: (hov.value - v) / v for k, v in f.meta.references.items() if isinstance(v, (int, float))},
                }
                print(f"{path.name} seg {i + 1}: {m} {r.status} hover {row['methods'][m]['hover_thrust']} "
                      f"refs {f.meta.references}", flush=True)
            rows.append(row)
    doc = {"benchmark": "real_logs", "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
           "methods": methods, "args": {"min_rate": args.min_rate, "min_duration": args.min_duration,
                                        "max_duration": args.max_duration}, "rows": rows}
    out = atomic_write_text(args.out, json.dumps(doc, indent=2, default=lambda o: None))
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
