"""How cost and accuracy grow with the record length and the amount of data (issue 12).

Flights: the paper mission on the Table 1 vehicle, longer records made by flying its figure-eight, yaw sweep and
heave part (3.5-15 s of the paper reference, which starts and ends in hover at the same point) again and again
after the first 15 s (``long_mission``), with the harness's per-seed dither; written as a tlog, read back with
``load_source`` (noise estimated from the data), m and d known (the EKF's anchors; least squares and the PINN
estimate the groups, which do not depend on them).

- record length: 15, 60, 240 s at 100 Hz;
- amount of data, on the 60 s record: 100 %, 10 %, 1 % of the samples, i.e. the log decimated to 10 Hz and 1 Hz
  (every channel, commands included: what a lower-rate log gives; 1 Hz cannot resolve the rotational dynamics);
  and, for the output-error reference and its bound only, the measurements thinned with the commands kept at
  100 Hz (``sparse`` rows).

Methods: quadflow's least squares, EKF and PINN through ``quadflow.identify.fit`` (PINN where affordable:
``--pinn-max-s``), the output-error reference (``benchmarks/oe.py``, 3 s segments, started from the least-squares
estimate), and the Cramér–Rao bound (3 s segments) at each setting. Per run: wall and CPU time, relative error of
each group, worst group. Writes ``benchmarks/results/scaling.json`` and ``.md``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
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

from quadflow.params import GROUP_NAMES, PLUS_PAPER, TABLE1  # noqa: E402

LOOP = (3.5, 15.0)  # the part of the paper reference flown again and again


def long_mission(duration: float) -> Any:
    """The paper mission, then its 3.5-15 s part repeated up to ``duration`` seconds."""
    from quadflow.control import PAPER, Mission

    a, b = LOOP

    def build(t: np.ndarray) -> Any:
        t = np.asarray(t, float)
        tt = np.where(t < b, t, a + np.mod(t - b, b - a))
        return PAPER.build(tt)

    return Mission(name=f"paper-loop-{duration:g}s", duration=duration,
                   description=f"paper mission, then its {a}-{b} s part repeated to {duration:g} s", build=build)


def make_long_case(seed: int, duration: float, folder: Path) -> lp.Case:
    from quadflow.control import Excitation
    from quadflow.sources.cosim import fly

    exc = Excitation(kind="multisine", amplitude=lp.DITHER_RMS, f_min=0.5, f_max=8.0, n_freqs=12, t_start=2.0,
                     seed=10_000 + seed)
    mission = "paper" if duration <= 15.0 else long_mission(duration)
    flight = fly(mission, params=TABLE1, layout=PLUS_PAPER, noise=lp.NOISY, seed=seed, excitation=exc,
                 duration=duration)
    return lp.write_case(flight, TABLE1, "tlog", folder, f"paper-s{seed}-{duration:g}s", "noisy")


def decimate(fl: Any, every: int) -> Any:
    """Every ``every``-th sample of every channel (a lower-rate log of the same flight)."""
    from quadflow.flight import Flight

    if every == 1:
        return fl
    idx = np.arange(0, fl.n, every)
    return Flight(fl.t[idx], fl.inputs.iloc[idx], fl.states.iloc[idx], fl.measurements.iloc[idx],
                  dataclasses.replace(fl.meta, sample_rate=0.0))


def _timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float, float]:
    """``fn(*args, **kwargs)``, its wall and CPU seconds."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - w, time.process_time() - c


def run_setting(case: lp.Case, fl: Any, methods: list[str], label: dict[str, Any], every_sparse: int = 1
                ) -> list[dict[str, Any]]:
    from quadflow.identify import fit

    tg = case.truth.groups()
    known = {"m": case.truth.m, "d": case.truth.d}
    rows = []
    lsq_theta = None
    for m in methods:
        base = {**label, "method": m, "n_samples": int(fl.n)}
        try:
            if m == "oe":
                th0 = lsq_theta if lsq_theta is not None else np.asarray(fit(fl, "lsq").theta, float)
                res, w, c = _timed(oe.fit_oe, fl, th0, segment_s=3.0, every=every_sparse)
                rel, status = (res.theta - tg) / tg, f"least_squares status {res.status}"
                extra = {"rel_std": dict(zip(GROUP_NAMES, res.rel_std.tolist())), "chi2_dof": res.chi2_dof}
            elif m == "crb":
                b, w, c = _timed(oe.crb, case.truth_flight, tg, lp.NOISY, segment_s=3.0,
                                 every=max(every_sparse, label.get("every", 1)))
                rows.append({**base, "crb_rel": dict(zip(GROUP_NAMES, b.tolist())), "wall_s": w, "cpu_s": c})
                continue
            else:
                r, w, c = _timed(fit, fl, m, known=known)
                if m == "lsq":
                    lsq_theta = np.asarray(r.theta, float)
                rel, status = (np.asarray(r.theta, float) - tg) / tg, str(r.status)
                extra = {}
        except Exception as e:  # a setting a method cannot handle is a result, recorded
            rows.append({**base, "error": f"{type(e).__name__}: {e}"[:400]})
            print(f"  {label} {m}: ERROR {e}"[:300], flush=True)
            continue
        relv = dict(zip(GROUP_NAMES, [float(x) if np.isfinite(x) else None for x in rel]))
        finite = [abs(x) for x in relv.values() if x is not None]
        rows.append({**base, "status": status, "rel": relv, "worst_abs_rel": max(finite) if finite else None,
                     "wall_s": w, "cpu_s": c, **extra})
        print(f"  {label} {m}: {status} worst {rows[-1]['worst_abs_rel']} wall {w:.1f}s cpu {c:.1f}s", flush=True)
    return rows


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.3f} %"


def markdown(o: dict[str, Any]) -> str:
    L = ["# Scaling with record length and amount of data", "", f"{o['date']}, {o['machine']['note']}.", "",
         "| setting | samples | method | status | b/m | d·b/Jx | d·b/Jy | k/Jz | Jz/Jx | worst | wall [s] | CPU [s] |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in o["rows"]:
        name = r["setting"]
        if "error" in r:
            L.append(f"| {name} | {r['n_samples']} | {r['method']} | error: {r['error'][:80]} | | | | | | | | |")
        elif r["method"] == "crb":
            L.append(f"| {name} | {r['n_samples']} | Cramér–Rao bound | | "
                     + " | ".join(f"{100 * r['crb_rel'][g]:.3f} %" for g in GROUP_NAMES)
                     + f" | {100 * max(r['crb_rel'].values()):.3f} % | {r['wall_s']:.1f} | {r['cpu_s']:.1f} |")
        else:
            L.append(f"| {name} | {r['n_samples']} | {r['method']} | {r['status']} | "
                     + " | ".join("—" if r["rel"][g] is None else f"{100 * r['rel'][g]:+.3f} %" for g in GROUP_NAMES)
                     + f" | {_pct(r['worst_abs_rel'])}"
                     + f" | {r['wall_s']:.1f} | {r['cpu_s']:.1f} |")
    L += ["", "Skipped: " + ("; ".join(o["skipped"]) if o["skipped"] else "nothing"), ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", default="15,60,240")
    ap.add_argument("--fractions", default="1,0.1,0.01", help="data fractions on the --fraction-record record")
    ap.add_argument("--fraction-record", type=float, default=60.0)
    ap.add_argument("--methods", default="lsq,ekf,oe,crb,pinn")
    ap.add_argument("--pinn-max-s", type=float, default=240.0, help="skip the PINN on records longer than this")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "scaling.json")
    a = ap.parse_args(argv)
    from quadflow.pipeline import load_source

    methods = [m for m in a.methods.split(",") if m]
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    skipped: list[str] = []
    lengths = [float(x) for x in a.lengths.split(",") if x]
    fracs = [float(x) for x in a.fractions.split(",") if x]
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as tmp:
        cases: dict[float, tuple[lp.Case, Any]] = {}
        for L in sorted(set(lengths) | ({a.fraction_record} if fracs else set())):
            case, wcase, _ = _timed(make_long_case, a.seed, L, Path(tmp))
            (fl, *_), wread, _ = _timed(load_source, case.path)
            cases[L] = (case, fl)
            print(f"record {L:g} s: fly + write {wcase:.1f} s, read {wread:.1f} s, {fl.n} samples", flush=True)
            rows.append({"setting": f"{L:g} s log", "method": "write+read", "n_samples": int(fl.n),
                         "write_s": wcase, "read_s": wread})
        for L in lengths:
            case, fl = cases[L]
            ms = [m for m in methods if m != "pinn" or L <= a.pinn_max_s]
            if len(ms) < len(methods):
                skipped.append(f"PINN on the {L:g} s record (--pinn-max-s {a.pinn_max_s:g})")
            rows += run_setting(case, fl, ms, {"setting": f"{L:g} s, 100 %", "length_s": L, "fraction": 1.0})
        case, fl = cases.get(a.fraction_record, (None, None))
        for fr in fracs:
            if fr == 1.0 or case is None:
                continue
            every = int(round(1.0 / fr))
            dfl = decimate(fl, every)
            ms = [m for m in methods if m not in ("crb",)]
            if dfl.n < 20:
                skipped.append(f"{fr:.0%} of the {a.fraction_record:g} s record: {dfl.n} samples")
                continue
            rows += run_setting(case, dfl, ms, {"setting": f"{a.fraction_record:g} s, {fr:.0%} (log at "
                                                f"{100 * fr:g} Hz)", "length_s": a.fraction_record,
                                                "fraction": fr, "every": every})
            if "oe" in methods or "crb" in methods:
                rows += run_setting(case, fl, [m for m in ("oe", "crb") if m in methods],
                                    {"setting": f"{a.fraction_record:g} s, {fr:.0%} of the measurements (commands "
                                                "at 100 Hz)", "length_s": a.fraction_record, "fraction": fr,
                                     "sparse": True}, every_sparse=every)
    o = {"benchmark": "bench_scaling", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
         "machine": machine(), "seed": a.seed, "methods": methods, "rows": rows, "skipped": skipped,
         "elapsed_s": time.perf_counter() - t0}
    o["rows_md"] = [r for r in rows if r.get("method") != "write+read"]
    write_result(a.out, o, markdown({**o, "rows": o["rows_md"]}))
    print(markdown({**o, "rows": o["rows_md"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
