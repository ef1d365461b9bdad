"""The efficient reference and the bound: output-error least squares and the Cramér–Rao bound on the log path,
and every method's error as a multiple of the bound.

Cases: exactly those of ``bench_log_path.py`` (``logpath.make_case(seed, "tlog", vehicle=paper|random,
velocities="noisy")``, distinct flights): the same flights, so the errors of least squares, the EKF and the PINN
are taken from its result file (``--log-path``, default ``benchmarks/results/log_path.json``, rows with format tlog
and noisy velocities) and set beside the reference fitted here:

- output-error least squares (``benchmarks/oe.py``: ``scipy.optimize.least_squares`` over the record, multiple
  shooting with 3 s segments, the read log's commands and noise estimate, started from quadflow's least squares);
- the Cramér–Rao bound of each flight at its truth with the simulation's known noise: with 3 s segments
  (``crb_3s``: the bound for estimators that leave each segment's start free, as the reference does) and for one
  trajectory over the whole record (``crb_record``: exact commands, continuity used; the tightest). Neither
  includes the rounding of the commands a log stores (PWM in whole microseconds).

Per method and group: RMS relative error over the flights, RMS error / bound (``x CRB``: 1 is efficient), and for
the reference its RMS z (error / its own sigma). Writes ``benchmarks/results/output_error.json`` and ``.md``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import logpath as lp  # noqa: E402
import oe  # noqa: E402
from benchutil import machine, write_result  # noqa: E402

from quadflow.params import GROUP_NAMES  # noqa: E402


def _rms(v: list[float | None]) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(math.sqrt(np.mean(np.square(v)))) if v else None


def one(vehicle: str, seed: int, folder: Path) -> dict[str, Any]:
    from quadflow.identify import fit
    from quadflow.pipeline import load_source

    case = lp.make_case(seed, "tlog", folder, vehicle=vehicle, velocities="noisy")
    fl = load_source(case.path)[0]
    tg = case.truth.groups()
    th0 = np.asarray(fit(fl, "lsq").theta, float)
    res = oe.fit_oe(fl, th0, segment_s=3.0)
    w0 = time.perf_counter()
    b3 = oe.crb(case.truth_flight, tg, lp.NOISY, segment_s=3.0)
    try:
        brec = oe.crb(case.truth_flight, tg, lp.NOISY, segment_s=None)
    except np.linalg.LinAlgError:
        brec = np.full(5, np.nan)
    crb_s = time.perf_counter() - w0
    rel = (res.theta - tg) / tg
    case.path.unlink(missing_ok=True)
    row = {"vehicle": vehicle, "seed": seed, "oe_rel": dict(zip(GROUP_NAMES, rel.tolist())),
           "oe_rel_std": dict(zip(GROUP_NAMES, res.rel_std.tolist())), "oe_chi2_dof": res.chi2_dof,
           "oe_wall_s": res.seconds, "oe_nfev": res.nfev, "oe_status": res.status,
           "crb_3s": dict(zip(GROUP_NAMES, b3.tolist())), "crb_record": dict(zip(GROUP_NAMES, brec.tolist())),
           "crb_s": crb_s}
    print(f"{vehicle} s{seed}: OE worst {np.max(np.abs(rel)):.3%} in {res.seconds:.1f}s (nfev {res.nfev}), "
          f"CRB3 max {np.max(b3):.3%}, CRB record max {np.nanmax(brec):.3%}", flush=True)
    return row


def summarise(rows: list[dict[str, Any]], lp_rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for veh in sorted({r["vehicle"] for r in rows}):
        rs = [r for r in rows if r["vehicle"] == veh]
        seeds = {r["seed"] for r in rs}
        crb3 = {g: float(np.sqrt(np.mean([r["crb_3s"][g] ** 2 for r in rs]))) for g in GROUP_NAMES}
        crbr = {g: _rms([r["crb_record"][g] for r in rs]) for g in GROUP_NAMES}
        s: dict[str, Any] = {"n": len(rs), "crb_3s": crb3, "crb_record": crbr, "methods": {}}
        per = {"oe": [r["oe_rel"] for r in rs]}
        for m in ("lsq", "ekf", "pinn"):
            got = [r for r in lp_rows if r.get("method") == m and r.get("vehicle") == veh and r.get("seed") in seeds
                   and r.get("format") == "tlog" and r.get("velocities") == "noisy" and "error" not in r]
            if got:
                per[m] = [{g: r["groups"][g]["rel"] for g in GROUP_NAMES} for r in got]
        for m, rels in per.items():
            rms = {g: _rms([x[g] for x in rels]) for g in GROUP_NAMES}
            s["methods"][m] = {
                "n": len(rels), "rms_rel": rms,
                "x_crb_3s": {g: (None if rms[g] is None else rms[g] / crb3[g]) for g in GROUP_NAMES},
                "x_crb_record": {g: (None if rms[g] is None or not crbr[g] else rms[g] / crbr[g])
                                 for g in GROUP_NAMES}}
        s["methods"]["oe"]["rms_z"] = {g: _rms([r["oe_rel"][g] / r["oe_rel_std"][g] for r in rs]) for g in GROUP_NAMES}
        s["oe_wall_s_mean"] = float(np.mean([r["oe_wall_s"] for r in rs]))
        out[veh] = s
    return out


def markdown(o: dict[str, Any]) -> str:
    L = ["# Output-error reference and Cramér–Rao bound (log path, noisy velocities)", "",
         f"{o['date']}, {o['machine']['note']}. Errors of lsq, ekf, pinn from `{o['log_path_file']}` "
         f"({o.get('log_path_budget')} budget, same flights).", ""]
    for veh, s in o["summary"].items():
        L += [f"## {veh} vehicle ({s['n']} flights; OE fit {s['oe_wall_s_mean']:.1f} s)", "",
              "| | " + " | ".join(GROUP_NAMES) + " |", "|---|" + "---|" * len(GROUP_NAMES),
              "| CRB, 3 s segments | " + " | ".join(f"{100 * s['crb_3s'][g]:.4f} %" for g in GROUP_NAMES) + " |",
              "| CRB, whole record | " + " | ".join("—" if s["crb_record"][g] is None else
                                                     f"{100 * s['crb_record'][g]:.4f} %" for g in GROUP_NAMES) + " |"]
        for m, q in s["methods"].items():
            L.append(f"| {m}: RMS error (× CRB 3 s) | " + " | ".join(
                "—" if q["rms_rel"][g] is None else f"{100 * q['rms_rel'][g]:.3f} % ({q['x_crb_3s'][g]:.1f}×)"
                for g in GROUP_NAMES) + f" | n={q['n']}")
        z = s["methods"]["oe"].get("rms_z", {})
        L.append("| oe: RMS error/σ | " + " | ".join("—" if z.get(g) is None else f"{z[g]:.2f}" for g in GROUP_NAMES)
                 + " |")
        L.append("")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--vehicles", type=int, default=5)
    ap.add_argument("--log-path", type=Path, default=HERE / "results" / "log_path.json")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "output_error.json")
    a = ap.parse_args(argv)
    lpo = json.loads(a.log_path.read_text()) if a.log_path.exists() else {"rows": []}
    if not lpo["rows"]:
        print(f"note: {a.log_path} missing or empty: only the reference and the bound", flush=True)
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-oe-") as tmp:
        for s in range(a.seeds):
            rows.append(one("paper", s, Path(tmp)))
        for s in range(a.vehicles):
            rows.append(one("random", s, Path(tmp)))
    o = {"benchmark": "bench_output_error", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
         "machine": machine(), "log_path_file": str(a.log_path.relative_to(HERE.parent)
                                                    if a.log_path.is_relative_to(HERE.parent) else a.log_path),
         "log_path_budget": lpo.get("budget"), "log_path_date": lpo.get("date"), "noise": lp.NOISY,
         "summary": summarise(rows, lpo["rows"]), "rows": rows, "elapsed_s": time.perf_counter() - t0}
    write_result(a.out, o, markdown(o))
    print(markdown(o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
