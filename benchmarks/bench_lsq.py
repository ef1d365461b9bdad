"""Least-squares benchmark: accuracy over noise seeds on the paper scenario, and time per fit.

Scenario: Table 1 vehicle, the paper-like 15 s mission at 100 Hz flown in closed loop by
:func:`quadflow.sources.cosim.fly`, measurement noise 0.05 m on positions and 0.01 rad on angles (the
co-simulation default), no anchors. For every seed: relative error of each group, its reported standard
deviation, the z-score (error / reported std). Summary: mean and RMS relative error, RMS z-score and 2-sigma
coverage per group, the noiseless error, and the fit time (median, with and without the free-run simulation).

Run: ``python benchmarks/bench_lsq.py [--seeds 10] [--seed0 100] [--out benchmarks/results/lsq.json]``. The LSQ
window defaults were chosen on seeds 0-19; the default ``--seed0 100`` is an out-of-sample check
(``--seed0 0`` reproduces the tuning seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.identify import lsq  # noqa: E402
from quadflow.metrics import free_run_prediction  # noqa: E402
from quadflow.model import OUTPUT_NAMES, QuadModel  # noqa: E402
from quadflow.params import GROUP_NAMES, TABLE1  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=100,
                    help="first noise seed (default 100: out of sample; the defaults were tuned on 0-19)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "lsq.json")
    args = ap.parse_args(argv)
    try:
        from quadflow.sources.cosim import fly
    except ImportError as e:  # the co-simulation is another engineer's module
        print(f"quadflow.sources.cosim.fly is not available ({e}); benchmark not run", file=sys.stderr)
        return 1

    truth = TABLE1.groups()
    load0 = os.getloadavg()
    per_seed = []
    times_full, times_fast = [], []
    for seed in range(args.seed0, args.seed0 + args.seeds):
        f = fly("paper", seed=seed)
        t0 = time.perf_counter()
        r = lsq.fit(f)
        times_full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        lsq.fit(f, config=lsq.LSQConfig(free_run=False))
        times_fast.append(time.perf_counter() - t0)
        sd = np.sqrt(np.diag(r.theta_cov))
        fr = free_run_prediction(QuadModel(layout=f.meta.layout), f, r.theta, fraction=0.7, horizon_s=1.0)
        per_seed.append({
            "seed": seed, "status": r.status,
            "rel_error_pct": dict(zip(GROUP_NAMES, (100 * (r.theta - truth) / truth).tolist())),
            "rel_std_pct": dict(zip(GROUP_NAMES, (100 * sd / truth).tolist())),
            "z": dict(zip(GROUP_NAMES, ((r.theta - truth) / sd).tolist())),
            "free_run_divergence_s": r.diagnostics["free_run_divergence_s"],
            "heldout_free_run_1s_MAE": {v: float(fr.indices.loc[v, "MAE"]) for v in OUTPUT_NAMES},
        })
        print(f"seed {seed}: " + " ".join(f"{g} {per_seed[-1]['rel_error_pct'][g]:+.3f}%" for g in GROUP_NAMES))
    E = np.array([[s["rel_error_pct"][g] for g in GROUP_NAMES] for s in per_seed])
    Z = np.array([[s["z"][g] for g in GROUP_NAMES] for s in per_seed])
    SD = np.array([[s["rel_std_pct"][g] for g in GROUP_NAMES] for s in per_seed])
    clean = fly("paper", seed=0, noise={c: 0.0 for c in OUTPUT_NAMES})
    rc = lsq.fit(clean)
    summary = {
        g: {"mean_rel_error_pct": float(E[:, i].mean()), "rms_rel_error_pct": float(np.sqrt((E[:, i] ** 2).mean())),
            "max_abs_rel_error_pct": float(np.abs(E[:, i]).max()), "mean_reported_std_pct": float(SD[:, i].mean()),
            "rms_z": float(np.sqrt((Z[:, i] ** 2).mean())), "coverage_2sigma": float((np.abs(Z[:, i]) < 2).mean()),
            "noiseless_rel_error_pct": float(100 * (rc.theta[i] - truth[i]) / truth[i])}
        for i, g in enumerate(GROUP_NAMES)}
    doc = {
        "benchmark": "lsq", "scenario": "paper mission 15 s @ 100 Hz, Table 1, noise 0.05 m / 0.01 rad, known={}",
        "seeds": list(range(args.seed0, args.seed0 + args.seeds)), "summary": summary,
        "time_per_fit_s": {"median_with_free_run": float(np.median(times_full)),
                           "median_without_free_run": float(np.median(times_fast)),
                           "max_with_free_run": float(np.max(times_full))},
        "windows_s_noisy": r.diagnostics["windows_s"],
        "windows_s_noiseless": rc.diagnostics["windows_s"],
        "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "loadavg_start": list(load0), "loadavg_end": list(os.getloadavg()),
                    "note": "shared 2-core machine with other engineers' jobs running: timings are pessimistic"},
        "per_seed": per_seed,
    }
    atomic_write_text(args.out, json.dumps(doc, indent=2))
    for g in GROUP_NAMES:
        s = summary[g]
        print(f"{g:12s} rms {s['rms_rel_error_pct']:.3f}%  mean {s['mean_rel_error_pct']:+.3f}%  "
              f"std {s['mean_reported_std_pct']:.3f}%  rmsZ {s['rms_z']:.2f}  cov2s {s['coverage_2sigma']:.0%}  "
              f"noiseless {s['noiseless_rel_error_pct']:+.4f}%")
    print(f"time per fit: {doc['time_per_fit_s']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
