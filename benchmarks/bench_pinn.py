"""Accuracy and speed benchmark of the PINN identifier (quadflow.identify.pinn).

Scenario (the paper's): Table-1 truth, the paper-like 15 s mission at 100 Hz flown in closed loop
(``quadflow.sources.cosim.fly(mission="paper")``), measured x y z phi theta psi with sigma 0.05 m / 0.01 rad.
For each noise seed: our default configuration told nothing, the same with m and d known, and (on the first
``--paper-seeds`` seeds) the paper's configuration ``PINNConfig.paper()``. Then ``--vehicles`` random plausible
quadrotors (mass 0.3-2 kg, arm 0.1-0.3 m, thrust-to-weight 1.8-3), each on one noise seed, judged at twice the
tolerance. Reported: RMS relative error per group and parameter over seeds, reconstructed-state MAE, fit time,
status, and the coverage of the reported standard deviations (|error| / std).

Usage::

    python benchmarks/bench_pinn.py --seeds 10 --paper-seeds 3 --vehicles 5
    python benchmarks/bench_pinn.py --seeds 2 --paper-seeds 1 --vehicles 0 --out /tmp/pinn.json
    python benchmarks/bench_pinn.py --paper-seeds 0 --keep-previous   # skip the slow paper fits, keep their
                                                                       # previous numbers (labelled as such)

Writes ``benchmarks/results/pinn.json`` and ``pinn.md`` (atomically). Timings are wall-clock on whatever the
machine is doing: say in the report whether it was loaded.
"""

from __future__ import annotations

import argparse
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

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from quadflow.identify import pinn  # noqa: E402
from quadflow.identify.pinn import PINNConfig  # noqa: E402
from quadflow.params import GROUP_NAMES, TABLE1, QuadParams  # noqa: E402
from quadflow.sources import cosim  # noqa: E402

TARGET_GROUPS = {"b_over_m": 0.001, "db_over_Jx": 0.01, "db_over_Jy": 0.01, "k_over_Jz": 0.01, "Jz_over_Jx": 0.01}
TARGET_PARAMS = {"Jx": 0.01, "Jy": 0.01, "Jz": 0.01, "k": 0.01, "b": 0.001}
TARGET_MAE = {"position_m": 0.004, "angle_rad": 0.001}
KNOWN = {"m": TABLE1.m, "d": TABLE1.d}
ABLATIONS: dict[str, dict[str, Any]] = {
    "pointwise residual (collocation, autograd)": {"residual": "pointwise"},
    "no continuity terms": {"continuity": 0.0},
    "no scaling of time and outputs": {"scale": False},
    "windows of 1 s": {"window": 1.0},
    "Xavier-scale first layer (0.35)": {"first_scale": 0.35},
    "no equation-error steps on the groups in the ramp": {"theta_iters": 0},
    "nominal initial guess instead of least squares": {"init": "nominal"},
}


def random_vehicle(rng: np.random.Generator) -> QuadParams:
    """A plausible quadrotor: mass 0.3-2 kg, arm 0.1-0.3 m, thrust-to-weight 1.8-3, inertia ~ m d^2."""
    m = float(rng.uniform(0.3, 2.0))
    d = float(rng.uniform(0.1, 0.3))
    tw = float(rng.uniform(1.8, 3.0))
    b = tw * m * 9.81 / 4.0
    jx = m * d * d * float(rng.uniform(1.2, 2.0))
    jy = jx * float(rng.uniform(0.8, 1.0))
    jz = (jx + jy) * float(rng.uniform(0.65, 0.9))
    k = b * float(rng.uniform(0.01, 0.03))
    return QuadParams(m=m, d=d, Jx=jx, Jy=jy, Jz=jz, b=b, k=k)


def _summary(res: Any, flight: Any) -> dict[str, Any]:
    truth = flight.meta.true_params
    tg = truth.groups()
    rel = ((res.theta - tg) / tg).tolist()
    std = None if res.theta_cov is None else np.sqrt(np.maximum(np.diag(res.theta_cov), 0.0))
    z = None if std is None else (np.abs(res.theta - tg) / np.where(std > 0, std, np.nan)).tolist()
    S = res.states[list(flight.states.columns)].to_numpy()
    mae = np.mean(np.abs(S - flight.S), axis=0)
    params = {}
    for p, e in res.params.items():
        if e.value is not None and e.status != "known":
            params[p] = {"value": e.value, "std": e.std, "rel_error": e.rel_error}
    return {
        "status": res.status, "message": res.message, "elapsed_s": res.elapsed_s,
        "theta": res.theta.tolist(), "rel_error": dict(zip(GROUP_NAMES, rel)),
        "rel_std": None if std is None else dict(zip(GROUP_NAMES, (std / tg).tolist())),
        "abs_error_over_std": None if z is None else dict(zip(GROUP_NAMES, z)),
        "params": params,
        "mae_position_m": float(np.max(mae[:3])), "mae_angle_rad": float(np.max(mae[6:9])),
        "mae_per_state": dict(zip(flight.states.columns, mae.tolist())),
        "final_losses": res.diagnostics.get("final_losses"), "timing_s": res.diagnostics.get("timing_s"),
        "init_source": res.diagnostics.get("init_source"), "device": res.diagnostics.get("device"),
        "rel_std_free_segments": {k: dict(zip(GROUP_NAMES, (np.asarray(v) / tg).tolist()))
                                  for k, v in (res.diagnostics.get("theta_std_free_segments") or {}).items()},
    }


def _rms(rows: list[dict[str, Any]], key: str, names: list[str]) -> dict[str, float | None]:
    out = {}
    for n in names:
        v = [r[key][n]["rel_error"] if key == "params" else r[key][n] for r in rows
             if (r[key] is not None and n in r[key])]
        v = [x for x in v if x is not None and math.isfinite(x)]
        out[n] = float(math.sqrt(np.mean(np.square(v)))) if v else None
    return out


def _aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    if not rows:
        return {}
    z = [list(r["abs_error_over_std"].values()) for r in rows if r["abs_error_over_std"] is not None]
    zf = np.array(z, dtype=float).ravel() if z else np.array([])
    zf = zf[np.isfinite(zf)]
    return {
        "n": len(rows),
        "rms_rel_error_groups": _rms(rows, "rel_error", list(GROUP_NAMES)),
        "rms_rel_error_params": _rms(rows, "params", list(TARGET_PARAMS)),
        "mean_rel_std_groups": {g: float(np.mean([r["rel_std"][g] for r in rows if r["rel_std"]]))
                                for g in GROUP_NAMES} if any(r["rel_std"] for r in rows) else None,
        "coverage_1sigma": float(np.mean(zf <= 1.0)) if zf.size else None,
        "coverage_2sigma": float(np.mean(zf <= 2.0)) if zf.size else None,
        "max_mae_position_m": float(max(r["mae_position_m"] for r in rows)),
        "max_mae_angle_rad": float(max(r["mae_angle_rad"] for r in rows)),
        "mean_elapsed_s": float(np.mean([r["elapsed_s"] for r in rows])),
        "max_elapsed_s": float(np.max([r["elapsed_s"] for r in rows])),
        "statuses": {s: sum(r["status"] == s for r in rows) for s in {r["status"] for r in rows}},
    }


def _verdict(agg: dict[str, Any], factor: float = 1.0, with_params: bool = False) -> dict[str, bool]:
    out = {}
    for g, tol in TARGET_GROUPS.items():
        v = agg["rms_rel_error_groups"].get(g)
        out[g] = v is not None and v <= factor * tol
    if with_params:
        for p, tol in TARGET_PARAMS.items():
            v = agg["rms_rel_error_params"].get(p)
            out[p] = v is not None and v <= factor * tol
    out["mae_position"] = agg["max_mae_position_m"] <= factor * TARGET_MAE["position_m"]
    out["mae_angle"] = agg["max_mae_angle_rad"] <= factor * TARGET_MAE["angle_rad"]
    return out


def _pct(row: dict[str, Any]) -> str:
    return str(np.round(100 * np.array(list(row["rel_error"].values())), 3))


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fmt(v: float | None, pct: bool = True) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.3f} %" if pct else f"{v:.4g}"


def markdown(report: dict[str, Any]) -> str:
    lines = ["# PINN benchmark (quadflow.identify.pinn)", "",
             f"Run {report['date_utc']} on {report['machine']}; torch {report['torch']}; "
             f"{report['torch_threads']} torch thread(s). {report['load_note']}", "",
             f"Scenario: {report['scenario']}", ""]
    for key, title in (("ours_told_nothing", "Ours (default config), told nothing"),
                       ("ours_known_m_d", "Ours, m and d known"),
                       ("ours_30pct_off", "Ours, told nothing, initial guess 30 % off (+30/-30/+30/-30/+30)"),
                       ("paper_told_nothing", "Paper configuration (4x80 tanh over the record, 2nd-order residual)"),
                       ("random_vehicles", "Random plausible quadrotors (ours, told nothing; targets x2)")):
        agg = report["aggregate"].get(key)
        if not agg:
            continue
        old = report.get("carried_over", {}).get(key)
        lines += [f"## {title} — {agg['n']} run(s)", ""]
        if old:
            lines += [f"**From the previous run ({old.get('date_utc')}), with that run's code and default "
                      "configuration; not re-run this time.**", ""]
        lines += [ "| quantity | RMS rel. error | target | mean rel. std |",
                  "|---|---|---|---|"]
        factor = 2.0 if key == "random_vehicles" else 1.0
        for g in GROUP_NAMES:
            ms = agg["mean_rel_std_groups"][g] if agg.get("mean_rel_std_groups") else None
            lines.append(f"| {g} | {_fmt(agg['rms_rel_error_groups'][g])} | {_fmt(factor * TARGET_GROUPS[g])} | "
                         f"{_fmt(ms)} |")
        if key == "ours_known_m_d":
            for p, tol in TARGET_PARAMS.items():
                lines.append(f"| {p} | {_fmt(agg['rms_rel_error_params'].get(p))} | {_fmt(tol)} | |")
        lines += ["", f"- state MAE (worst run, worst channel): position {agg['max_mae_position_m']:.4f} m "
                      f"(target {factor * TARGET_MAE['position_m']}), angle {agg['max_mae_angle_rad']:.5f} rad "
                      f"(target {factor * TARGET_MAE['angle_rad']})",
                  f"- fit time: mean {agg['mean_elapsed_s']:.1f} s, max {agg['max_elapsed_s']:.1f} s",
                  f"- status: {agg['statuses']}",
                  f"- coverage of the reported std: |err| <= 1 std in {_fmt(agg['coverage_1sigma'])} and "
                  f"<= 2 std in {_fmt(agg['coverage_2sigma'])} of group estimates", ""]
        if key in report.get("verdict", {}):
            ok = report["verdict"][key]
            lines += ["- targets met: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in ok.items()), ""]
    if report.get("ablations"):
        old = report.get("carried_over", {}).get("ablations")
        lines += ["## Ablations (seed 0, one change to the default at a time)", ""]
        if old:
            lines += [f"**From the previous run ({old.get('date_utc')}), changes relative to that run's default "
                      "configuration; not re-run this time.**", ""]
        lines += [
                  "| change | " + " | ".join(GROUP_NAMES) + " | pos MAE [m] | angle MAE [rad] | time [s] |",
                  "|---|" + "---|" * (len(GROUP_NAMES) + 3)]
        for label, r in report["ablations"].items():
            errs = " | ".join(f"{100 * r['rel_error'][g]:+.2f} %" for g in GROUP_NAMES)
            lines.append(f"| {label} | {errs} | {r['mae_position_m']:.4f} | {r['mae_angle_rad']:.5f} | "
                         f"{r['elapsed_s']:.1f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _carry_previous(report: dict[str, Any], path: Path) -> None:
    """Copy the sections this run skipped from the previous results file ``path`` (if any) into ``report``,
    recording under ``report["carried_over"]`` which ones and from which run (they were made with that run's
    code and default configuration, not this one's)."""
    if not path.is_file():
        return
    try:
        prev = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        print(f"--keep-previous: {path} unreadable ({e}); nothing carried over", file=sys.stderr)
        return
    src = {"date_utc": prev.get("date_utc"), "config_ours": prev.get("config_ours")}
    carried: dict[str, Any] = dict(prev.get("carried_over") or {})
    for key in report["aggregate"]:
        if report["aggregate"][key] or not (prev.get("aggregate") or {}).get(key):
            carried.pop(key, None)
            continue
        report["aggregate"][key] = prev["aggregate"][key]
        report["runs"][key] = prev.get("runs", {}).get(key, [])
        if key in prev.get("verdict", {}):
            report["verdict"][key] = prev["verdict"][key]
        carried[key] = carried.get(key) or src
        if key == "paper_told_nothing" and prev.get("config_paper") is not None:
            report["config_paper"] = prev["config_paper"]  # the configuration those carried numbers were made with
    if not report["ablations"] and prev.get("ablations"):
        report["ablations"] = prev["ablations"]
        carried["ablations"] = carried.get("ablations") or src
    elif report["ablations"]:
        carried.pop("ablations", None)
    report["carried_over"] = carried


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="noise seeds of the paper scenario (default 10)")
    ap.add_argument("--paper-seeds", type=int, default=3, help="seeds also fitted with PINNConfig.paper()")
    ap.add_argument("--vehicles", type=int, default=5, help="random quadrotors (default 5)")
    ap.add_argument("--offstart", type=int, default=1,
                    help="seeds also fitted from an initial guess 30 %% off the truth (default 1)")
    ap.add_argument("--ablations", action="store_true",
                    help="also fit seed 0 with one choice of the default changed at a time")
    ap.add_argument("--no-known", action="store_true", help="skip the m, d known fits")
    ap.add_argument("--load-note", default="", help="free text on the machine load, recorded in the results")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "pinn.json")
    ap.add_argument("--keep-previous", action="store_true",
                    help="sections not run this time (count 0, --no-known, no --ablations) keep their numbers from "
                         "the existing --out file, labelled as from that previous run")
    a = ap.parse_args(argv)
    if a.seeds < 0 or a.paper_seeds < 0 or a.vehicles < 0:
        ap.error("counts must be >= 0")
    cfg = PINNConfig()
    runs: dict[str, list[dict[str, Any]]] = {"ours_told_nothing": [], "ours_known_m_d": [], "ours_30pct_off": [],
                                             "paper_told_nothing": [], "random_vehicles": []}
    t0 = time.time()
    load0 = os.getloadavg()
    for s in range(a.seeds):
        fl = cosim.fly(mission="paper", seed=s)
        r = pinn.fit(fl, config=cfg)
        runs["ours_told_nothing"].append({"seed": s, **_summary(r, fl)})
        print(f"seed {s} ours: {_pct(runs['ours_told_nothing'][-1])}"
              f" % in {r.elapsed_s:.1f} s ({r.status})", flush=True)
        if not a.no_known:
            rk = pinn.fit(fl, known=KNOWN, config=cfg)
            runs["ours_known_m_d"].append({"seed": s, **_summary(rk, fl)})
        if s < a.offstart:
            off = dict(zip(GROUP_NAMES, (TABLE1.groups() * np.array([1.3, 0.7, 1.3, 0.7, 1.3])).tolist()))
            ro = pinn.fit(fl, initial=off, config=cfg)
            runs["ours_30pct_off"].append({"seed": s, **_summary(ro, fl)})
            print(f"seed {s} 30% off: {_pct(runs['ours_30pct_off'][-1])}"
                  f" % in {ro.elapsed_s:.1f} s ({ro.status})", flush=True)
        if s < a.paper_seeds:
            rp = pinn.fit(fl, config=PINNConfig.paper())
            runs["paper_told_nothing"].append({"seed": s, **_summary(rp, fl)})
            print(f"seed {s} paper: {_pct(runs['paper_told_nothing'][-1])}"
                  f" % in {rp.elapsed_s:.1f} s ({rp.status})", flush=True)
    ablations = {}
    if a.ablations:
        fl = cosim.fly(mission="paper", seed=0)
        for label, changes in ABLATIONS.items():
            r = pinn.fit(fl, config=cfg.with_(**changes))
            ablations[label] = {"changes": changes, **_summary(r, fl)}
            print(f"ablation {label}: {_pct(ablations[label])}"
                  f" % in {r.elapsed_s:.1f} s ({r.status})", flush=True)
    rng = np.random.default_rng(2024)
    for v in range(a.vehicles):
        params = random_vehicle(rng)
        try:
            fl = cosim.fly(mission="paper", params=params, seed=100 + v)
        except Exception as e:  # a vehicle the mission controller cannot fly is recorded, not fatal
            runs["random_vehicles"].append({"vehicle": params.as_dict(), "status": "not_flown", "message": str(e)})
            continue
        r = pinn.fit(fl, config=cfg)
        runs["random_vehicles"].append({"vehicle": params.as_dict(), **_summary(r, fl)})
        print(f"vehicle {v} {params}: {_pct(runs['random_vehicles'][-1])}"
              f" % in {r.elapsed_s:.1f} s ({r.status})", flush=True)
    load1 = os.getloadavg()
    flown = {k: [r for r in v if "rel_error" in r] for k, v in runs.items()}
    agg = {k: _aggregate(v) for k, v in flown.items()}
    verdict = {}
    if agg["ours_told_nothing"]:
        verdict["ours_told_nothing"] = _verdict(agg["ours_told_nothing"])
    if agg["ours_known_m_d"]:
        verdict["ours_known_m_d"] = _verdict(agg["ours_known_m_d"], with_params=True)
    if agg["ours_30pct_off"]:
        verdict["ours_30pct_off"] = _verdict(agg["ours_30pct_off"])
    if agg["paper_told_nothing"]:
        verdict["paper_told_nothing"] = _verdict(agg["paper_told_nothing"])
    if agg["random_vehicles"]:
        verdict["random_vehicles"] = _verdict(agg["random_vehicles"], factor=2.0)
    note = (f"load average {load0[0]:.1f} at start, {load1[0]:.1f} at end on {os.cpu_count()} CPUs"
            + (" (machine shared with other engineers: timings are loaded)" if max(load0[0], load1[0]) > 1.5 else "")
            + (f"; {a.load_note}" if a.load_note else ""))
    report = {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, {platform.python_implementation()} "
                   f"{platform.python_version()}",
        "torch": torch.__version__, "torch_threads": cfg.num_threads, "load_note": note,
        "wall_s": time.time() - t0,
        "args": {"seeds": a.seeds, "paper_seeds": a.paper_seeds, "vehicles": a.vehicles, "offstart": a.offstart,
                 "known": not a.no_known},
        "scenario": "Table-1 truth, cosim.fly(mission='paper'), 15 s at 100 Hz, measured x y z phi theta psi with "
                    "sigma 0.05 m / 0.01 rad, noise seed = run seed; random vehicles on seeds 100+",
        "config_ours": cfg.to_dict(), "config_paper": PINNConfig.paper().to_dict(),
        "targets": {"groups": TARGET_GROUPS, "params_with_m_d": TARGET_PARAMS, "mae": TARGET_MAE,
                    "random_vehicles": "twice the tolerance"},
        "aggregate": agg, "verdict": verdict, "ablations": ablations, "runs": runs,
    }
    if a.keep_previous:
        _carry_previous(report, a.out)
    _write_atomic(a.out, json.dumps(report, indent=1, default=float) + "\n")
    _write_atomic(a.out.with_suffix(".md"), markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
