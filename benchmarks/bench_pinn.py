"""Accuracy, calibration and speed of the PINN identifier on the user's path (quadflow.identify.pinn; issue 7).

Every accuracy number here is measured the way a user gets it (DESIGN.md §8): a simulated flight of the paper
mission is written as a log file (``benchmarks/logpath.py``: quadflow's own tlog writer, or pymavlink's encoder),
read back with ``quadflow.pipeline.load_source`` exactly as a user's log (all 12 states from the autopilot's
estimate, noise estimated from the data, PWM commands quantised to whole microseconds), fitted with
``PINNConfig()`` and scored against the truth the harness kept aside. Sections:

- ``paper_blind``: the Table-1 vehicle, noise seeds 0..N-1 (``--seeds``), told nothing;
- ``paper_known_m_d``: the same logs with m and d given (``known={"m", "d"}``): Jx, Jy, Jz, b, k;
- ``random_vehicles``: random plausible quadrotors (``logpath.random_vehicle``, ArduPilot quad X;
  ``--vehicle-seeds``) and random vehicles rescaled to thrust-to-weight 1.2 so that they saturate their motors on
  ~10 % of the samples (``--saturating-seeds``), told nothing; targets at twice the tolerance;
- ``paper_smooth_velocities``: the paper vehicle with noise-free velocity channels (an autopilot's smooth
  estimate), told nothing;
- ``pymavlink`` (``--pymavlink N``): paper-vehicle flights as quad-X tlogs made with pymavlink's encoder;
- ``calibration`` (``--calibration P,S,R``): calibration (RMS error/sigma, 95 % coverage) over many more flights
  than the full fits afford: P paper-vehicle flights (noisy velocities), S with smooth velocities and R random
  vehicles, each through the log path, fitted by the output-error stage alone (:func:`oe_only`: the stage that
  decides the reported groups and their covariance, started from the measured states and the LSQ initial guess
  instead of the networks' trajectory). Where a full fit of the same flight exists in this run its groups are
  compared with the stage-only ones (``consistency``: the largest difference in reported sigmas), which is what
  makes the stage-only count stand for ``pinn.fit``. Physical parameters with m, d given follow from the groups
  by the exact log-linear relations (``PARAM_FROM_GROUPS``) with the groups' covariance.

Every seed flies its own flight (``logpath.fly_case(..., flights="distinct")``: 0.3 % multisine dither with the
seed's phases); ``--flights same`` flies the paper scenario exactly, the seeds then share one command sequence
and one PWM-rounding error, so a coverage count over them sees that error once.

Reported per section: RMS relative error per group (and parameter with m, d), the networks' own estimate
(``theta_pinn``, before the output-error refinement) for comparison, RMS of error/sigma per group and the 95 %
coverage, reconstructed-state MAE against the true states (mean over x y z, over phi theta psi), fit times (wall
and CPU seconds of the fitting process: on a loaded shared machine the CPU time is what an unloaded 2-core machine
would take, torch using one thread), statuses.

Usage::

    python benchmarks/bench_pinn.py                       # the full run (10 + 10 + 4 + 2 + 10 fits)
    python benchmarks/bench_pinn.py --seeds 2 --vehicle-seeds 0 --saturating-seeds 0 --smooth 1 \
        --out /tmp/pinn.json
    python benchmarks/bench_pinn.py --seeds 0 --no-known --vehicle-seeds '' --saturating-seeds '' --smooth 0 \
        --calibration 30,20,20 --out /tmp/pinn-cal.json   # the stage-only calibration count alone

Writes ``benchmarks/results/pinn.json`` and ``pinn.md`` (atomically).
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

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

import logpath as lp  # noqa: E402
import torch  # noqa: E402

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.identify import pinn  # noqa: E402
from quadflow.identify.pinn import PINNConfig  # noqa: E402
from quadflow.model import STATE_NAMES  # noqa: E402
from quadflow.params import GROUP_NAMES, TABLE1  # noqa: E402

TARGET_GROUPS = {"b_over_m": 0.001, "db_over_Jx": 0.01, "db_over_Jy": 0.01, "k_over_Jz": 0.01, "Jz_over_Jx": 0.02}
TARGET_PARAMS = {"Jx": 0.01, "Jy": 0.01, "Jz": 0.01, "k": 0.01, "b": 0.001}
TARGET_MAE = {"position_m": 0.004, "angle_rad": 0.001}
TARGET_TIME_S = 45.0
TARGET_Z = (0.5, 2.0)
TARGET_COVERAGE = 0.85
DEFAULT_VEHICLE_SEEDS = "0,1,2,3"
DEFAULT_SATURATING_SEEDS = "0,1"
SATURATING_TW = 1.2
"""Thrust-to-weight ratio the saturating vehicles are rescaled to (b and k scaled together): logpath's random
vehicles (thrust-to-weight 1.6-3) never saturate on the paper mission; at 1.2 seeds 0 and 1 saturate on 11 % and
9.5 % of the samples."""


def saturating_case(seed: int, folder: Path, flights: str = "distinct") -> lp.Case:
    """Random vehicle ``seed`` with its thrust (b, k) scaled to thrust-to-weight :data:`SATURATING_TW`, flown on the
    paper mission (ArduPilot quad X, noisy velocities) and written as a tlog through the harness."""
    import dataclasses

    from quadflow.sources.cosim import fly

    p = lp.random_vehicle(np.random.default_rng(1000 + seed))
    f = SATURATING_TW / (4 * p.b / (p.m * 9.81))
    p = dataclasses.replace(p, b=p.b * f, k=p.k * f)
    from quadflow.control import Excitation

    exc = (Excitation(kind="multisine", amplitude=lp.DITHER_RMS, f_min=0.5, f_max=8.0, n_freqs=12, t_start=2.0,
                      seed=10_000 + seed) if flights == "distinct" else None)  # as logpath.fly_case
    flight = fly("paper", params=p, layout=lp.ARDUPILOT_QUAD_X, noise=lp.NOISY, seed=seed, excitation=exc)
    return lp.write_case(flight, p, "tlog", folder, f"saturating-s{seed}-noisy-tlog", "noisy")


def _fit(case: lp.Case, known: dict[str, float] | None, cfg: PINNConfig) -> dict[str, Any]:
    """Read the case's log as a user would, fit, score; wall and CPU time of the fit."""
    from quadflow.pipeline import load_source

    fl = load_source(case.path)
    if len(fl) != 1:
        raise RuntimeError(f"{case.path}: expected one airborne segment, got {len(fl)}")
    fl = fl[0]
    t0, c0 = time.perf_counter(), time.process_time()
    r = pinn.fit(fl, known=known, config=cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sc = lp.score(r, case, fl)
    tg = case.truth.groups()
    tp = np.asarray(r.diagnostics.get("theta_pinn", r.theta), dtype=float)
    oe = r.diagnostics.get("output_error") or {}
    return {
        "case": case.name, "fmt": case.fmt, "velocities": case.velocities, "saturation": case.saturation,
        "status": str(r.status), "message": r.message, "wall_s": wall, "cpu_s": cpu,
        "groups": sc.groups, "params": sc.params, "state_mae": sc.state_mae, "noise": sc.noise,
        "rel_pinn_only": dict(zip(GROUP_NAMES, ((tp - tg) / tg).tolist())),
        "oe": {k: oe.get(k) for k in ("converged", "iterations", "step_over_std", "junction_gap_rms",
                                      "input_quantum", "sigma", "autocorr_factor", "std_parts")},
        "timing_s": r.diagnostics.get("timing_s"), "warnings": list(r.warnings),
        "truth": case.truth.as_dict() if hasattr(case.truth, "as_dict") else None,
    }


def _rms(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None and math.isfinite(x)]
    return float(math.sqrt(np.mean(np.square(v)))) if v else None


def _aggregate(rows: list[dict[str, Any]], with_params: bool = False) -> dict[str, Any]:
    if not rows:
        return {}
    out: dict[str, Any] = {"n": len(rows)}
    out["rms_rel_groups"] = {g: _rms([r["groups"][g]["rel"] for r in rows]) for g in GROUP_NAMES}
    out["rms_rel_groups_pinn_only"] = {g: _rms([r["rel_pinn_only"][g] for r in rows]) for g in GROUP_NAMES}
    out["rms_z_groups"] = {g: _rms([r["groups"][g]["z"] for r in rows]) for g in GROUP_NAMES}
    out["coverage95_groups"] = {
        g: float(np.mean([r["groups"][g]["z"] is not None and abs(r["groups"][g]["z"]) <= 1.959964 for r in rows]))
        for g in GROUP_NAMES}
    out["mean_rel_std_groups"] = {
        g: float(np.mean([r["groups"][g]["std"] / abs(r["groups"][g]["truth"]) for r in rows
                          if r["groups"][g]["std"]])) for g in GROUP_NAMES}
    out["min_std_over_abs_error"] = {
        g: float(min((r["groups"][g]["std"] or 0.0) / max(abs(r["groups"][g]["value"] - r["groups"][g]["truth"]),
                                                           1e-300) for r in rows)) for g in GROUP_NAMES}
    if with_params:
        names = sorted({p for r in rows for p in r["params"]})
        out["rms_rel_params"] = {p: _rms([r["params"][p]["rel"] for r in rows if p in r["params"]]) for p in names}
        out["rms_z_params"] = {p: _rms([r["params"][p]["z"] for r in rows if p in r["params"]]) for p in names}
        out["coverage95_params"] = {p: float(np.mean([r["params"][p]["z"] is not None and
                                                      abs(r["params"][p]["z"]) <= 1.959964
                                                      for r in rows if p in r["params"]])) for p in names}
    maes = [r["state_mae"] for r in rows if r["state_mae"]]
    if maes:
        out["mean_mae_position_m"] = float(np.mean([m["position_m"] for m in maes]))
        out["max_mae_position_m"] = float(np.max([m["position_m"] for m in maes]))
        out["mean_mae_angle_rad"] = float(np.mean([m["angle_rad"] for m in maes]))
        out["max_mae_angle_rad"] = float(np.max([m["angle_rad"] for m in maes]))
    out["mean_wall_s"] = float(np.mean([r["wall_s"] for r in rows]))
    out["max_wall_s"] = float(np.max([r["wall_s"] for r in rows]))
    out["mean_cpu_s"] = float(np.mean([r["cpu_s"] for r in rows]))
    out["max_cpu_s"] = float(np.max([r["cpu_s"] for r in rows]))
    out["statuses"] = {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})}
    return out


def _verdict(agg: dict[str, Any], factor: float, with_params: bool) -> dict[str, Any]:
    v: dict[str, Any] = {}
    for g, tol in TARGET_GROUPS.items():
        e = agg["rms_rel_groups"][g]
        v[g] = {"rms": e, "target": factor * tol, "met": e is not None and e <= factor * tol}
    if with_params:
        for p, tol in TARGET_PARAMS.items():
            e = agg.get("rms_rel_params", {}).get(p)
            v[p] = {"rms": e, "target": factor * tol, "met": e is not None and e <= factor * tol}
    for g in GROUP_NAMES:
        z, c = agg["rms_z_groups"][g], agg["coverage95_groups"][g]
        v[f"calibration {g}"] = {"rms_z": z, "coverage95": c,
                                 "met": z is not None and TARGET_Z[0] <= z <= TARGET_Z[1] and c >= TARGET_COVERAGE}
    if with_params:
        for p in TARGET_PARAMS:
            z, c = agg.get("rms_z_params", {}).get(p), agg.get("coverage95_params", {}).get(p)
            if z is not None:
                v[f"calibration {p}"] = {"rms_z": z, "coverage95": c,
                                         "met": TARGET_Z[0] <= z <= TARGET_Z[1] and c >= TARGET_COVERAGE}
    # with noise-free velocity channels the issue asks for the targets or sigma >= |error| / 3
    v["sigma >= |error|/3 on every flight"] = {"min_std_over_abs_error": min(agg["min_std_over_abs_error"].values()),
                                               "met": min(agg["min_std_over_abs_error"].values()) >= 1 / 3}
    if "max_mae_position_m" in agg:
        v["state MAE position"] = {"mean": agg["mean_mae_position_m"], "max": agg["max_mae_position_m"],
                                   "target": factor * TARGET_MAE["position_m"],
                                   "met": agg["max_mae_position_m"] <= factor * TARGET_MAE["position_m"]}
        v["state MAE angle"] = {"mean": agg["mean_mae_angle_rad"], "max": agg["max_mae_angle_rad"],
                                "target": factor * TARGET_MAE["angle_rad"],
                                "met": agg["max_mae_angle_rad"] <= factor * TARGET_MAE["angle_rad"]}
    v["fit time (CPU s)"] = {"max": agg["max_cpu_s"], "target": TARGET_TIME_S,
                             "met": agg["max_cpu_s"] <= TARGET_TIME_S}
    return v


# ------------------------------------------------------------------------------------------ stage-only calibration
PARAM_FROM_GROUPS = {"Jx": (1, -1, 0, 0, 0), "Jy": (1, 0, -1, 0, 0), "Jz": (1, -1, 0, 0, 1), "k": (1, -1, 0, 1, 1),
                     "b": (1, 0, 0, 0, 0)}
"""With m and d given, log p = c . log(groups) + const: b = m (b/m), Jx = d b / (d b/Jx), Jz = (Jz/Jx) Jx,
k = (k/Jz) Jz (exact, so a parameter's relative error and variance follow from the groups')."""


def oe_only(fl: Any, known: dict[str, float] | None = None) -> Any:
    """The output-error stage of ``pinn.fit`` on its own (:func:`pinn.output_error_refine` with the inputs ``fit``
    gives it: the observed channels, the flight's noise figures, the training floors, the detected command
    quantum, the default segment and block), started from the measured states (missing ones from smoothed
    derivatives) and the LSQ initial guess instead of the networks' trajectory and groups."""
    from quadflow.identify.base import Prior, model_for

    cfg = PINNConfig()
    prior = Prior.build(known, None, None)
    warnings: list[str] = []
    chans, Y, sig0 = pinn.observations(fl, warnings)
    sig0 = np.array([s if s > 0 else pinn.noise_from_data(Y[:, i]) for i, s in enumerate(sig0)])
    spread = np.array([pinn.spread(Y[:, i]) for i in range(len(chans))])
    sig_train = np.maximum(sig0, np.maximum(cfg.sigma_floor * spread, 1e-9))
    sig_min = np.maximum(sig0, 1e-7 * spread)
    model = model_for(fl, small_angle=cfg.small_angle)
    theta0, _ = pinn.initial_theta(fl, prior, cfg, model, warnings)
    ch = [STATE_NAMES.index(c) for c in chans]
    S0 = pinn.pseudo_states(fl, chans, Y, cfg.small_angle) if len(ch) < 12 else np.zeros((fl.n, 12))
    S0[:, ch] = pinn.fill_missing(Y)
    return pinn.output_error_refine(
        model, Y, ch, fl.U, fl.dt, theta0, S0, segment=cfg.cov_segment or fl.duration, sigma=sig_train,
        sigma_min=sig_min, free=pinn.free_groups(prior.known), bounds=pinn.group_bounds(prior),
        iters=cfg.polish_iters, substeps=cfg.rk4_substeps, block=cfg.cov_block,
        quantum=pinn.input_quantum(fl.U))


def _calib_row(section: str, case: lp.Case, oe: Any, wall: float) -> dict[str, Any]:
    tg = case.truth.groups()
    th, C = np.asarray(oe.theta, float), np.asarray(oe.cov, float)
    sd = np.sqrt(np.diag(C))
    groups = {g: {"value": float(th[i]), "std": float(sd[i]), "truth": float(tg[i]),
                  "rel": float(th[i] / tg[i] - 1), "z": float((th[i] - tg[i]) / sd[i])}
              for i, g in enumerate(GROUP_NAMES)}
    Cr = C / np.outer(tg, tg)
    params = {}
    for p, c in PARAM_FROM_GROUPS.items():
        a = np.asarray(c, float)
        r, s = float(a @ np.log(th / tg)), float(math.sqrt(a @ Cr @ a))
        params[p] = {"rel": r, "rel_std": s, "z": r / s}
    return {"section": section, "case": case.name, "converged": bool(oe.converged), "groups": groups,
            "params_m_d_given": params, "tau": oe.tau.tolist(), "hac_factor": oe.parts.get("hac_factor"),
            "std_parts": oe.parts, "wall_s": wall}


def _calib_aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def stats(zs: list[float]) -> dict[str, float]:
        z = np.asarray(zs, float)
        rz, cv = float(math.sqrt(np.mean(z * z))), float(np.mean(np.abs(z) <= 1.959964))
        return {"rms_z": rz, "coverage95": cv, "mean_z": float(np.mean(z)),
                "met": TARGET_Z[0] <= rz <= TARGET_Z[1] and cv >= TARGET_COVERAGE}
    out: dict[str, Any] = {"n": len(rows), "converged": sum(r["converged"] for r in rows)}
    out["groups"] = {g: {**stats([r["groups"][g]["z"] for r in rows]),
                         "rms_rel": _rms([r["groups"][g]["rel"] for r in rows])} for g in GROUP_NAMES}
    out["params_m_d_given"] = {p: {**stats([r["params_m_d_given"][p]["z"] for r in rows]),
                                   "rms_rel": _rms([r["params_m_d_given"][p]["rel"] for r in rows])}
                               for p in PARAM_FROM_GROUPS}
    return out


def calibration_run(counts: tuple[int, int, int], folder: Path, flights: str,
                    full: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """The stage-only calibration count (module docstring) and its consistency with this run's full fits."""
    from quadflow.pipeline import load_source

    rows: dict[str, list[dict[str, Any]]] = {"paper_noisy": [], "paper_smooth": [], "random": []}
    spec = (("paper_noisy", "paper", "noisy"), ("paper_smooth", "paper", "smooth"), ("random", "random", "noisy"))
    for n, (key, veh, vel) in zip(counts, spec):
        for s in range(n):
            case = lp.make_case(s, "tlog", folder, vehicle=veh, velocities=vel, flights=flights)
            fl = load_source(case.path)[0]
            t0 = time.perf_counter()
            oe = oe_only(fl)
            row = _calib_row(key, case, oe, time.perf_counter() - t0)
            rows[key].append(row)
            print(f"calibration {key:13s} {case.name:30s} z " + " ".join(
                f"{row['groups'][g]['z']:+.2f}" for g in GROUP_NAMES), flush=True)
    full_by_case = {r["case"]: r for k in ("paper_blind", "paper_smooth_velocities", "random_vehicles")
                    for r in full.get(k, [])}
    diffs = []
    for rs in rows.values():
        for r in rs:
            f = full_by_case.get(r["case"])
            if f is not None:
                d = max(abs(f["groups"][g]["value"] - r["groups"][g]["value"]) / f["groups"][g]["std"]
                        for g in GROUP_NAMES)
                diffs.append({"case": r["case"], "max_diff_over_sigma": float(d)})
    agg = {k: _calib_aggregate(v) for k, v in rows.items() if v}
    return {"aggregate": agg, "runs": rows, "consistency": diffs}


def _pct(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{100 * x:.{digits}f} %"


def markdown(rep: dict[str, Any]) -> str:
    L = ["# PINN on the log path (quadflow.identify.pinn)", "",
         f"Run {rep['date_utc']} on {rep['machine']}; torch {rep['torch']}, {rep['torch_threads']} torch thread. "
         f"{rep['load_note']}", "",
         "Each flight: the paper mission simulated, written as a log (quadflow's tlog writer unless stated), read "
         "back with `load_source` (all 12 states, noise estimated from the data, PWM quantised to 1 us), fitted "
         "with `PINNConfig()` (networks + output-error refinement), scored against the harness's truth. "
         "Calibration: RMS of error/sigma per group (target 0.5-2) and 95 % coverage (target >= 85 %). "
         "Time: CPU seconds of the fit (one torch thread; on this shared machine the wall time is inflated by "
         "the other jobs, both are recorded; the first fit of a process also pays ~10 s of one-time imports).", ""]
    titles = {"paper_blind": "Paper vehicle, told nothing",
              "paper_known_m_d": "Paper vehicle, m and d given",
              "random_vehicles": "Random vehicles (quad X, incl. saturating), told nothing; targets x2",
              "paper_smooth_velocities": "Paper vehicle, noise-free velocity channels, told nothing",
              "pymavlink": "Paper vehicle, quad-X tlog from pymavlink's encoder, told nothing"}
    for key, title in titles.items():
        agg = rep["aggregate"].get(key)
        if not agg:
            continue
        L += [f"## {title} — {agg['n']} flight(s)", "",
              "| group | RMS rel. error | target | networks alone | RMS error/sigma | 95 % coverage | "
              "mean rel. sigma | min sigma/|error| |", "|---|---|---|---|---|---|---|---|"]
        factor = 2.0 if key == "random_vehicles" else 1.0
        for g in GROUP_NAMES:
            L.append(f"| {g} | {_pct(agg['rms_rel_groups'][g])} | {_pct(factor * TARGET_GROUPS[g], 1)} | "
                     f"{_pct(agg['rms_rel_groups_pinn_only'][g], 2)} | {agg['rms_z_groups'][g]:.2f} | "
                     f"{100 * agg['coverage95_groups'][g]:.0f} % | {_pct(agg['mean_rel_std_groups'][g])} | "
                     f"{agg['min_std_over_abs_error'][g]:.2f} |")
        if agg.get("rms_rel_params"):
            L += ["", "| parameter | RMS rel. error | target | RMS error/sigma | 95 % coverage |",
                  "|---|---|---|---|---|"]
            for p in TARGET_PARAMS:
                if p in agg["rms_rel_params"]:
                    L.append(f"| {p} | {_pct(agg['rms_rel_params'][p])} | {_pct(TARGET_PARAMS[p], 1)} | "
                             f"{agg['rms_z_params'][p]:.2f} | {100 * agg['coverage95_params'][p]:.0f} % |")
        L += [""]
        if "mean_mae_position_m" in agg:
            L.append(f"- state MAE (mean over x y z / phi theta psi): mean {1000 * agg['mean_mae_position_m']:.2f} mm"
                     f" / {1000 * agg['mean_mae_angle_rad']:.3f} mrad, worst flight "
                     f"{1000 * agg['max_mae_position_m']:.2f} mm / {1000 * agg['max_mae_angle_rad']:.3f} mrad "
                     f"(target {factor * 4:g} mm / {factor * 1:g} mrad)")
        L.append(f"- fit time: CPU mean {agg['mean_cpu_s']:.1f} s, max {agg['max_cpu_s']:.1f} s (target "
                 f"{TARGET_TIME_S:g} s); wall mean {agg['mean_wall_s']:.1f} s, max {agg['max_wall_s']:.1f} s")
        L.append(f"- status: {agg['statuses']}")
        ver = rep["verdict"].get(key, {})
        miss = [f"{k} ({_miss(v)})" for k, v in ver.items() if not v["met"]]
        L.append("- targets: " + ("all met" if not miss else "NOT met: " + "; ".join(miss)))
        L.append("")
    cal = rep.get("calibration")
    if cal:
        L += _calibration_md(cal, rep.get("args", {}).get("flights", "distinct"))
    L += ["## Per flight", "", "| section | flight | sat. | status | " + " | ".join(GROUP_NAMES) +
          " | pos MAE mm | ang MAE mrad | CPU s |", "|---|---|---|---|" + "---|" * (len(GROUP_NAMES) + 3)]
    for key, rows in rep["runs"].items():
        for r in rows:
            errs = " | ".join(f"{100 * r['groups'][g]['rel']:+.3f} % ({r['groups'][g]['z']:+.1f} s)"
                              for g in GROUP_NAMES)
            m = r["state_mae"] or {}
            L.append(f"| {key} | {r['case']} | {100 * r['saturation']:.0f} % | {r['status']} | {errs} | "
                     f"{1000 * m.get('position_m', float('nan')):.2f} | {1000 * m.get('angle_rad', float('nan')):.3f}"
                     f" | {r['cpu_s']:.1f} |")
    L += ["", "(each cell: relative error (error / reported sigma))", ""]
    return "\n".join(L) + "\n"


def _calibration_md(cal: dict[str, Any], flights: str) -> list[str]:
    titles = {"paper_noisy": "paper vehicle, noisy velocities", "paper_smooth": "paper vehicle, smooth velocities",
              "random": "random vehicles (quad X)"}
    L = ["## Calibration over many flights: the output-error stage alone", "",
         f"Flights: {flights} (one flight per seed{' with its own 0.3 % dither' if flights == 'distinct' else ''}), "
         "each written as a tlog and read back; the stage that decides `pinn.fit`'s groups and covariance run on its "
         "own from the measured states and the LSQ guess (`oe_only`). Physical parameters: m, d given, from the "
         "groups (exact log-linear relations). Cells: RMS error/sigma, 95 % coverage (target 0.5-2, >= 85 %).", "",
         "| flights | n | " + " | ".join(GROUP_NAMES) + " | " + " | ".join(PARAM_FROM_GROUPS) + " |",
         "|---|---|" + "---|" * (len(GROUP_NAMES) + len(PARAM_FROM_GROUPS))]
    for key, agg in cal["aggregate"].items():
        cells = [f"{v['rms_z']:.2f}, {100 * v['coverage95']:.0f} %" + ("" if v["met"] else " **miss**")
                 for v in list(agg["groups"].values()) + list(agg["params_m_d_given"].values())]
        L.append(f"| {titles.get(key, key)} | {agg['n']} | " + " | ".join(cells) + " |")
    L += ["", "RMS relative error: " + "; ".join(
        f"{titles.get(k, k)}: " + ", ".join(f"{g} {_pct(v['rms_rel'])}" for g, v in agg["groups"].items())
        for k, agg in cal["aggregate"].items())]
    if cal["consistency"]:
        worst = max(cal["consistency"], key=lambda d: d["max_diff_over_sigma"])
        L += ["", f"Consistency with the full fits of the same flights in this run ({len(cal['consistency'])} "
              f"flights): largest group difference {worst['max_diff_over_sigma']:.2g} sigma ({worst['case']})."]
    L.append("")
    return L


def _miss(v: dict[str, Any]) -> str:
    if "min_std_over_abs_error" in v:
        return f"worst sigma/|error| {v['min_std_over_abs_error']:.2f}"
    if "rms_z" in v:
        return f"RMS z {v['rms_z']:.2f}, coverage {100 * v['coverage95']:.0f} %"
    if "rms" in v:
        return f"{_pct(v['rms'])} > {_pct(v['target'], 2)}"
    if "max" in v and "mean" in v:
        return f"worst {v['max']:.4g} > {v['target']:.4g}"
    return f"{v.get('max'):.1f} > {v.get('target')}"


def finish(runs: dict[str, list[dict[str, Any]]], meta: dict[str, Any], out: Path,
           calibration: dict[str, Any] | None = None) -> dict[str, Any]:
    """Aggregate ``runs``, judge them against the targets, write ``out`` (JSON) and its Markdown twin."""
    agg = {k: _aggregate(v, with_params=(k == "paper_known_m_d")) for k, v in runs.items() if v}
    verdict = {k: _verdict(agg[k], 2.0 if k == "random_vehicles" else 1.0, k == "paper_known_m_d")
               for k in agg if agg[k]}
    rep = {**meta, "aggregate": agg, "verdict": verdict, "runs": runs, "calibration": calibration}
    atomic_write_text(out, json.dumps(rep, indent=1, default=float) + "\n")
    atomic_write_text(out.with_suffix(".md"), markdown(rep))
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="paper-vehicle noise seeds, blind and with m, d")
    ap.add_argument("--no-known", action="store_true", help="skip the m, d given fits")
    ap.add_argument("--vehicle-seeds", default=DEFAULT_VEHICLE_SEEDS,
                    help="random-vehicle seeds (logpath.random_vehicle(1000 + seed)), comma separated; '' for none")
    ap.add_argument("--saturating-seeds", default=DEFAULT_SATURATING_SEEDS,
                    help=f"random vehicles rescaled to thrust-to-weight {SATURATING_TW} (saturating), comma separated")
    ap.add_argument("--smooth", type=int, default=10, help="paper seeds with noise-free velocity channels")
    ap.add_argument("--pymavlink", type=int, default=0, help="paper seeds as pymavlink-encoded quad-X tlogs")
    ap.add_argument("--calibration", default="0,0,0",
                    help="stage-only calibration count: paper noisy, paper smooth, random-vehicle flights (P,S,R)")
    ap.add_argument("--flights", choices=("distinct", "same"), default="distinct",
                    help="distinct flights per seed (default) or the exact paper scenario for every seed")
    ap.add_argument("--load-note", default="")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "pinn.json")
    ap.add_argument("--logs", type=Path, default=None, help="folder for the logs (default: a temporary one)")
    a = ap.parse_args(argv)
    cfg = PINNConfig()
    folder = a.logs or Path(tempfile.mkdtemp(prefix="quadflow-bench-pinn-"))
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in ("paper_blind", "paper_known_m_d", "random_vehicles",
                                                             "paper_smooth_velocities", "pymavlink")}
    t_start = time.time()
    load0 = os.getloadavg()

    def one(key: str, case: lp.Case, known: dict[str, float] | None) -> None:
        row = _fit(case, known, cfg)
        runs[key].append(row)
        errs = " ".join(f"{100 * row['groups'][g]['rel']:+.3f}%({row['groups'][g]['z']:+.1f})" for g in GROUP_NAMES)
        print(f"{key:24s} {case.name:34s} {row['status']:13s} {errs}  mae {row['state_mae']}  "
              f"cpu {row['cpu_s']:.1f}s wall {row['wall_s']:.1f}s", flush=True)

    for s in range(a.seeds):
        case = lp.make_case(s, "tlog", folder, vehicle="paper", velocities="noisy", flights=a.flights)
        one("paper_blind", case, None)
        if not a.no_known:
            one("paper_known_m_d", case, {"m": TABLE1.m, "d": TABLE1.d})
    for s in [int(x) for x in a.vehicle_seeds.split(",") if x.strip()]:
        case = lp.make_case(s, "tlog", folder, vehicle="random", velocities="noisy", flights=a.flights)
        one("random_vehicles", case, None)
    for s in [int(x) for x in a.saturating_seeds.split(",") if x.strip()]:
        one("random_vehicles", saturating_case(s, folder, a.flights), None)
    for s in range(a.smooth):
        case = lp.make_case(s, "tlog", folder, vehicle="paper", velocities="smooth", flights=a.flights)
        one("paper_smooth_velocities", case, None)
    for s in range(a.pymavlink):
        case = lp.make_case(s, "tlog-pymavlink", folder, vehicle="paper", velocities="noisy",
                           flights=a.flights)
        one("pymavlink", case, None)
    counts = tuple(int(x) for x in a.calibration.split(","))
    if len(counts) != 3 or min(counts) < 0:
        raise SystemExit(f"--calibration wants three counts P,S,R >= 0, got {a.calibration!r}")
    calib = calibration_run(counts, folder, a.flights, runs) if sum(counts) else None
    load1 = os.getloadavg()
    note = (f"load average {load0[0]:.1f} at start, {load1[0]:.1f} at end on {os.cpu_count()} CPUs"
            + (" (machine shared with other developers: wall times are inflated)" if max(load0[0], load1[0]) > 1.5
               else "") + (f"; {a.load_note}" if a.load_note else ""))
    meta = {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "torch": torch.__version__, "torch_threads": cfg.num_threads, "load_note": note,
        "wall_s": time.time() - t_start,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
        "config": cfg.to_dict(),
        "targets": {"groups": TARGET_GROUPS, "params_with_m_d": TARGET_PARAMS, "mae": TARGET_MAE,
                    "time_s": TARGET_TIME_S, "rms_z": TARGET_Z, "coverage95": TARGET_COVERAGE,
                    "random_vehicles": "twice the tolerance"},
    }
    rep = finish(runs, meta, a.out, calib)
    print(markdown(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
