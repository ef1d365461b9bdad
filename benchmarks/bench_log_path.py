"""Log-path benchmark: simulated flights -> log files -> ``load_source`` -> each identifier -> scores vs the truth.

What a user sees: the flight arrives as a log (quadflow's tlog, DataFlash and ULog writers, and a tlog encoded with
pymavlink directly), the reader estimates the noise from the data, the identifiers are given only the anchors
(m and d, as the paper's EKF is told; least squares and the PINN estimate the groups, which do not depend on the
anchors) and never the truth. Scored here: relative error of every group and determined parameter, its sigma,
z = error / sigma (RMS z within [0.5, 2] means calibrated), 95 % coverage, reconstructed-state MAE, fit time and
status. Flights: the paper mission on the Table 1 vehicle (noise seeds) and on random plausible vehicles (targets
at 2x), with noisy velocity channels and with noise-free ("smooth") ones, as an autopilot's estimate.

Usage::

    python benchmarks/bench_log_path.py                   # full: 10 paper seeds + 5 vehicles, tlog, both modes,
                                                          # 3 seeds on the other formats
    python benchmarks/bench_log_path.py --budget quick    # 2 seeds, 1 vehicle, tlog and bin, noisy only
    python benchmarks/bench_log_path.py --methods lsq,ekf --out /tmp/lp.json

Writes ``benchmarks/results/log_path.json`` and ``log_path.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import logpath as lp  # noqa: E402

from quadflow.params import GROUP_NAMES  # noqa: E402

TARGETS = {
    "ekf": {"Jx": 0.005, "Jy": 0.005, "Jz": 0.01, "b": 0.0005, "k": 0.015},
    "pinn": {"b_over_m": 0.001, "db_over_Jx": 0.01, "db_over_Jy": 0.01, "k_over_Jz": 0.01, "Jz_over_Jx": 0.02,
             "Jx": 0.01, "Jy": 0.01, "Jz": 0.01, "k": 0.01, "b": 0.001},
    "lsq": {},
}
STATE_TARGETS = {"ekf": (0.005, 0.001), "pinn": (0.004, 0.001)}
BUDGETS = {
    "quick": {"paper_seeds": 2, "vehicles": 1, "formats": ("tlog", "bin"), "velocities": ("noisy",),
              "other_format_seeds": 1},
    "medium": {"paper_seeds": 5, "vehicles": 3, "formats": lp.FORMATS, "velocities": ("noisy", "smooth"),
               "other_format_seeds": 1},
    "full": {"paper_seeds": 10, "vehicles": 5, "formats": lp.FORMATS, "velocities": ("noisy", "smooth"),
             "other_format_seeds": 3},
}


def _cases(budget: dict[str, Any]) -> list[tuple[str, int, str, str]]:
    """(vehicle, seed, fmt, velocities) to run."""
    out = []
    for vel in budget["velocities"]:
        for s in range(budget["paper_seeds"]):
            out.append(("paper", s, "tlog", vel))
        for s in range(budget["vehicles"]):
            out.append(("random", s, "tlog", vel))
    for fmt in budget["formats"]:
        if fmt == "tlog":
            continue
        for s in range(budget["other_format_seeds"]):
            out.append(("paper", s, fmt, "noisy"))
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per (method, velocities, vehicle kind): RMS rel error, RMS z, 95 % coverage per quantity; state MAE; time."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        if "error" in r:
            continue
        key = (r["method"], r["velocities"], r["vehicle"])
        groups.setdefault(key, []).append(r)
    out = {}
    for (method, vel, veh), rs in sorted(groups.items()):
        q: dict[str, dict[str, Any]] = {}
        names = list(GROUP_NAMES) + sorted({p for r in rs for p in r["params"]})
        for name in names:
            ent = [r["groups"].get(name) or r["params"].get(name) for r in rs]
            ent = [e for e in ent if e is not None and e.get("rel") is not None]
            if not ent:
                continue
            zs = [e["z"] for e in ent if e.get("z") is not None]
            cover = [abs(z) <= 1.96 for z in zs]
            q[name] = {"n": len(ent), "rms_rel": lp.rms([e["rel"] for e in ent]),
                       "max_abs_rel": float(max(abs(e["rel"]) for e in ent)),
                       "rms_z": lp.rms(zs) if zs else None, "coverage95": float(np.mean(cover)) if cover else None,
                       "statuses": sorted({e["status"] for e in ent})}
        maes = [r["state_mae"] for r in rs if r["state_mae"]]
        out[f"{method}|{vel}|{veh}"] = {
            "method": method, "velocities": vel, "vehicle": veh, "n": len(rs), "quantities": q,
            "fit_status": {s: sum(r["status"] == s for r in rs) for s in sorted({r["status"] for r in rs})},
            "state_mae_pos_max": max((m["position_m"] for m in maes), default=None),
            "state_mae_pos_mean": float(np.mean([m["position_m"] for m in maes])) if maes else None,
            "state_mae_ang_max": max((m["angle_rad"] for m in maes), default=None),
            "state_mae_ang_mean": float(np.mean([m["angle_rad"] for m in maes])) if maes else None,
            "time_mean_s": float(np.mean([r["elapsed_s"] for r in rs])),
            "time_max_s": float(np.max([r["elapsed_s"] for r in rs])),
        }
    return out


def check(summary: dict[str, Any]) -> list[str]:
    """Lines saying which targets are met (targets x2 for random vehicles; calibration [0.5, 2], coverage 85 %)."""
    lines = []
    for key, s in summary.items():
        m, veh = s["method"], s["vehicle"]
        fac = 2.0 if veh == "random" else 1.0
        for name, tq in s["quantities"].items():
            tgt = TARGETS.get(m, {}).get(name)
            acc = "" if tgt is None else ("meets" if tq["rms_rel"] <= fac * tgt else "MISSES") + \
                f" {fac * tgt:.2%}"
            cal = ""
            if tq["rms_z"] is not None:
                ok = 0.5 <= tq["rms_z"] <= 2.0 and (tq["coverage95"] or 0) >= 0.85
                cal = f"calibration {'ok' if ok else 'OFF'} (RMS z {tq['rms_z']:.2f}, coverage {tq['coverage95']:.0%})"
            lines.append(f"{key} {name}: RMS {tq['rms_rel']:.3%} {acc}; {cal}")
        if m in STATE_TARGETS and s["state_mae_pos_max"] is not None:
            tp, ta = (fac * x for x in STATE_TARGETS[m])
            ok = s["state_mae_pos_max"] <= tp and s["state_mae_ang_max"] <= ta
            lines.append(f"{key} states: worst MAE {s['state_mae_pos_max']:.4f} m / {s['state_mae_ang_max']:.5f} rad "
                         f"({'meets' if ok else 'MISSES'} {tp:.3f} m / {ta:.4f} rad)")
    return lines


def markdown(o: dict[str, Any]) -> str:
    L = [f"# Log-path benchmark ({o['budget']}, {o.get('flights', 'same')} flights)", "",
         f"Run {o['date']} on {o['machine']['platform']}, "
         f"{o['machine']['cpus']} CPUs ({o['machine']['note']}); {o['n_cases']} logs, {o['elapsed_s']:.0f} s in all.",
         "", "Flights written as logs, read back with `load_source`, noise estimated from the data, anchors m and d "
         "given, truth used for scoring only. RMS relative error, RMS of error/sigma (calibrated: 0.5-2) and 95 % "
         "coverage per quantity; random vehicles are judged at twice the targets.", ""]
    for s in o["summary"].values():
        L.append(f"## {s['method']} — {s['vehicle']} vehicle, {s['velocities']} velocities ({s['n']} logs)")
        L.append("")
        L.append(f"status: {s['fit_status']}; time mean {s['time_mean_s']:.1f} s, max {s['time_max_s']:.1f} s")
        if s["state_mae_pos_max"] is not None:
            L.append(f"; reconstructed states MAE mean {s['state_mae_pos_mean']:.4f} m / {s['state_mae_ang_mean']:.5f} "
                     f"rad, worst {s['state_mae_pos_max']:.4f} m / {s['state_mae_ang_max']:.5f} rad")
        L.append("")
        L.append("| quantity | RMS error | max error | RMS z | coverage 95 % | target | statuses |")
        L.append("|---|---|---|---|---|---|---|")
        fac = 2.0 if s["vehicle"] == "random" else 1.0
        for name, q in s["quantities"].items():
            tgt = TARGETS.get(s["method"], {}).get(name)
            rz = "—" if q["rms_z"] is None else f"{q['rms_z']:.2f}"
            cv = "—" if q["coverage95"] is None else f"{q['coverage95']:.0%}"
            tg = "—" if tgt is None else f"{fac * tgt:.2%}"
            L.append(f"| {name} | {q['rms_rel']:.3%} | {q['max_abs_rel']:.3%} | {rz} | {cv} | {tg} | "
                     f"{', '.join(q['statuses'])} |")
        L.append("")
    L.append("## Targets")
    L.append("")
    L.extend(f"- {x}" for x in o["checks"])
    errs = [r for r in o["rows"] if "error" in r]
    if errs:
        L.append("")
        L.append("## Errors")
        L.extend(f"- {r['case']} {r['method']}: {r['error']}" for r in errs)
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="full")
    ap.add_argument("--methods", default="lsq,ekf,pinn")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "log_path.json")
    ap.add_argument("--flights", choices=("distinct", "same"), default="distinct",
                    help="distinct (default): each seed flies its own 0.3 %% dither, so seeds are distinct flights; "
                         "same: the paper scenario exactly, seeds differing only in measurement noise")
    a = ap.parse_args(argv)
    methods = tuple(m for m in a.methods.split(",") if m)
    budget = BUDGETS[a.budget]
    t_all = time.perf_counter()
    rows: list[dict[str, Any]] = []
    cases = _cases(budget)
    with tempfile.TemporaryDirectory(prefix="quadflow-logpath-") as tmp:
        for i, (veh, seed, fmt, vel) in enumerate(cases):
            case = lp.make_case(seed, fmt, Path(tmp), vehicle=veh, velocities=vel, flights=a.flights)
            known = {"m": case.truth.m, "d": case.truth.d}
            for m in methods:
                base = {"case": case.name, "vehicle": veh, "seed": seed, "format": fmt, "velocities": vel,
                        "method": m, "saturation": case.saturation}
                try:
                    (sc,), _ = lp.run_case(case, (m,), known)
                except Exception as e:  # a failure is a result here: recorded, the run goes on
                    rows.append({**base, "error": f"{type(e).__name__}: {e}"})
                    print(f"[{i + 1}/{len(cases)}] {case.name} {m}: ERROR {e}", flush=True)
                    continue
                rows.append({**base, **sc.to_dict()})
                worst = max((abs(d["rel"]) for d in sc.groups.values() if d["rel"] is not None), default=float("nan"))
                print(f"[{i + 1}/{len(cases)}] {case.name} {m}: {sc.status}, worst group {worst:.3%}, "
                      f"{sc.elapsed_s:.1f} s, states {sc.state_mae}", flush=True)
            case.path.unlink(missing_ok=True)
    summary = summarise(rows)
    o = {"benchmark": "bench_log_path", "budget": a.budget, "flights": a.flights,
         "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
         "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                     "note": "shared 2-core machine: times are wall-clock under load"},
         "n_cases": len(cases), "methods": list(methods), "summary": summary, "checks": check(summary),
         "rows": rows, "elapsed_s": time.perf_counter() - t_all}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmpf = a.out.with_suffix(".json.tmp")
    tmpf.write_text(json.dumps(o, indent=1, default=lambda x: None if isinstance(x, float) and not math.isfinite(x)
                               else str(x)))
    os.replace(tmpf, a.out)
    md = a.out.with_suffix(".md")
    md.write_text(markdown(o))
    print("\n".join(o["checks"]))
    print(f"written {a.out} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
