"""EKF identifier on the user's path: simulated flights written as logs, read back, fitted, scored against the truth.

Every case goes through ``benchmarks/logpath.py``: the paper mission is flown (Table 1 vehicle or a random
plausible one), written as a log (quadflow's tlog writer, a tlog encoded with pymavlink directly, DataFlash .bin or
ULog), read back with ``quadflow.pipeline.load_source`` exactly as a user's log, and fitted with m and d given as
``known`` (the paper's EKF setting; a user knows the mass and the arm). The noise is the reader's estimate; no
truth reaches the identifier. Velocities ``noisy`` (white noise on every channel: 0.05 m, 0.05 m/s, 0.01 rad,
0.01 rad/s) or ``smooth`` (written noise-free, as an autopilot's estimate).

Per group of cases (vehicle x format x velocities): RMS relative error per parameter and group, RMS of
error/sigma, coverage of the 95 % interval, converged fraction, smoothed-state MAE against the true states, fit
time (wall and CPU: the machine is shared). Targets (issue 7): paper vehicle Jx, Jy <= 0.5 %, Jz <= 1 %,
b <= 0.05 %, k <= 1.5 %, states <= 0.005 m / 0.001 rad; random vehicles 2x; calibration RMS(error/sigma) in
[0.5, 2] and coverage >= 85 %; with smooth velocities the targets or sigma >= |error| / 3.

Independence: the paper-vehicle "seeds" differ only in their measurement noise - the flight, hence the commands
and their PWM rounding, is the same for all ten (per layout), so the rounding's share of the error (on Jz and k
about as large as the measurement noise's) is one draw common to all of them and their coverage is not that of
independent flights. Each random vehicle flies its own flight. DataFlash carries the same flight and command levels
as the tlog (identical results); the pymavlink tlog and the ULog fly quad-X layouts (other flights), the ULog's
commands are float32 (no rounding). ``pooled`` summaries join all formats, each distinct flight once.

Also: the first fit in a fresh process (numba's on-disk cache: a cold cache compiles, the next process loads), and
the filter's speed against filterpy's ExtendedKalmanFilter on the same problem.

Writes ``benchmarks/results/ekf.json`` and ``ekf.md`` (atomic).

Usage: ``python benchmarks/bench_ekf.py [--seeds 10] [--random 0,1,5,7,8,10] [--formats tlog,bin,tlog-pymavlink]
[--velocities noisy,smooth] [--repeat 3]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import logpath  # noqa: E402

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.identify import ekf  # noqa: E402
from quadflow.identify.ekf import EKFConfig  # noqa: E402
from quadflow.params import GROUP_NAMES  # noqa: E402

UNKNOWN = ("Jx", "Jy", "Jz", "b", "k")
TARGET_REL = {"Jx": 0.005, "Jy": 0.005, "Jz": 0.01, "b": 0.0005, "k": 0.015}
TARGET_MAE = {"position_m": 0.005, "angle_rad": 0.001}
CLIP = (0.1, 0.99)  # the cascaded controller's command limits (quadflow.control)


# ------------------------------------------------------------------------------------------------ one case
def run_one(vehicle: str, seed: int, fmt: str, velocities: str, folder: Path) -> dict:
    from quadflow.pipeline import load_source

    case = logpath.make_case(seed, fmt, folder, vehicle=vehicle, velocities=velocities)
    U = case.truth_flight.U
    clip = float(np.mean(np.any((U <= CLIP[0] + 1e-9) | (U >= CLIP[1] - 1e-9), axis=1)))
    fl = load_source(case.path)[0]
    known = {"m": case.truth.m, "d": case.truth.d}
    w0, c0 = time.perf_counter(), time.process_time()
    r = ekf.fit(fl, known=known)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    sc = logpath.score(r, case, fl)
    d = r.diagnostics
    pn = d.get("process_noise", {})
    out = {"vehicle": vehicle, "seed": seed, "format": fmt, "velocities": velocities, "status": str(r.status),
           "message": r.message, "params": sc.params, "groups": sc.groups, "state_mae": sc.state_mae,
           "fit_wall_s": wall, "fit_cpu_s": cpu, "clip_fraction": clip, "saturation_0_1": case.saturation,
           "channels": d.get("channels"), "meas_sigma": d.get("meas_sigma"),
           "adaptation": {k: pn.get(k) for k in ("factors_decades", "density", "command_sigma_scale", "evaluations",
                                                 "seconds", "at_upper_bound", "objective_gain")},
           "nis_mean_per_channel": d.get("nis_mean", float("nan")) / max(d.get("nis_channels")
                                                                          or len(d.get("channels") or [1]), 1),
           "max_abs_lag1": max(abs(v) for v in d["innovation_stats"]["lag1"].values())
           if "innovation_stats" in d else None,
           "truth": case.truth.as_dict()}
    try:
        case.path.unlink()
    except OSError:
        pass
    return out


def _rms(v: list) -> float:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(math.sqrt(np.mean(np.square(v)))) if v else float("nan")


def summarise(rows: list[dict], factor: float) -> dict:
    """RMS errors, calibration and targets over ``rows`` (one vehicle kind x format x velocities)."""
    s: dict = {"n": len(rows), "converged_fraction": float(np.mean([r["status"] == "converged" for r in rows])),
               "statuses": [r["status"] for r in rows]}
    for key, names in (("params", UNKNOWN), ("groups", GROUP_NAMES)):
        block = {}
        for p in names:
            rel = [r[key][p]["rel"] for r in rows if p in r[key]]
            z = [r[key][p]["z"] for r in rows if p in r[key]]
            rs = [r[key][p]["std"] / abs(r[key][p]["value"]) for r in rows
                  if p in r[key] and r[key][p]["std"] and r[key][p]["value"]]
            zz = [x for x in z if x is not None and math.isfinite(x)]
            block[p] = {"rms_rel_error": _rms(rel), "mean_rel_error": float(np.mean(rel)) if rel else float("nan"),
                        "rms_z": _rms(z), "coverage95": float(np.mean(np.abs(zz) <= 1.959964)) if zz else float("nan"),
                        "mean_rel_std": float(np.mean(rs)) if rs else float("nan"),
                        "sigma_ge_third_error": float(np.mean([abs(x) <= 3.0 for x in zz])) if zz else float("nan")}
        s[key] = block
    for k in ("position_m", "angle_rad"):
        v = [r["state_mae"].get(k) for r in rows if r["state_mae"]]
        s[f"state_mae_{k}"] = float(np.mean(v)) if v else float("nan")
        s[f"state_mae_{k}_max"] = float(np.max(v)) if v else float("nan")
    s["fit_wall_s_mean"] = float(np.mean([r["fit_wall_s"] for r in rows]))
    s["fit_cpu_s_mean"] = float(np.mean([r["fit_cpu_s"] for r in rows]))
    s["clip_fraction"] = [round(r["clip_fraction"], 4) for r in rows]
    ok = {p: s["params"][p]["rms_rel_error"] <= factor * TARGET_REL[p] for p in UNKNOWN}
    ok["state_mae_position"] = s["state_mae_position_m"] <= factor * TARGET_MAE["position_m"]
    ok["state_mae_angle"] = s["state_mae_angle_rad"] <= factor * TARGET_MAE["angle_rad"]
    cal = {p: 0.5 <= s["params"][p]["rms_z"] <= 2.0 and s["params"][p]["coverage95"] >= 0.85 for p in UNKNOWN}
    third = {p: s["params"][p]["sigma_ge_third_error"] == 1.0 for p in UNKNOWN}
    s["check"] = {"factor": factor, "targets": ok, "targets_met": all(ok.values()), "calibration": cal,
                  "calibrated": all(cal.values()), "sigma_ge_third_error_all_cases": all(third.values())}
    return s


def _flight_layout(vehicle: str, fmt: str) -> str:
    """The layout logpath.make_case flies for this vehicle and format (the flight's identity with the seed)."""
    if fmt == "ulg":
        return "px4_quad_x"
    if fmt == "tlog-pymavlink" or vehicle == "random":
        return "ardupilot_quad_x"
    return "plus"


def pooled_summaries(rows: list[dict], vels: list[str]) -> dict:
    """Summaries over all formats, each distinct flight once (a flight is the vehicle, the seed and the layout
    flown: DataFlash carries the paper flight of quadflow's tlog, and a random vehicle's tlog, pymavlink tlog and
    DataFlash share one flight and its command levels); the first format in the order tlog, pymavlink tlog,
    ULog, DataFlash is kept."""
    pooled = {}
    for vel in vels:
        for vehicle, factor in (("paper", 1.0), ("random", 2.0)):
            seen, grp = set(), []
            order = {"tlog": 0, "tlog-pymavlink": 1, "ulg": 2, "bin": 3}
            for r in sorted(rows, key=lambda r: order.get(r.get("format"), 9)):
                if "error" in r or r["vehicle"] != vehicle or r["velocities"] != vel:
                    continue
                key = (r["seed"], _flight_layout(r["vehicle"], r["format"]))
                if key not in seen:
                    seen.add(key)
                    grp.append(r)
            if grp:
                s = summarise(grp, factor)
                s["formats"] = sorted({r["format"] for r in grp})
                pooled[f"{vehicle}/pooled/{vel}"] = s
    return pooled


# ------------------------------------------------------------------------------------------------ calibration
CAL_QUANTITIES = UNKNOWN + GROUP_NAMES


def calibration_summary(rows: list[dict]) -> dict:
    """Calibration over distinct flights (one vehicle kind x velocity mode, formats pooled): per reported
    parameter and group RMS(error/sigma), 95 % coverage, worst |error/sigma| and RMS / worst relative error;
    converged count. A row's physical parameters are in ``params``, its groups in ``groups``."""
    out: dict = {"n": len(rows), "converged": int(sum(r["status"] == "converged" for r in rows)),
                 "formats": sorted({r["format"] for r in rows}), "quantities": {}}
    for q in CAL_QUANTITIES:
        key = "params" if q in UNKNOWN else "groups"
        ent = [r[key][q] for r in rows if q in r[key] and r[key][q].get("z") is not None]
        z = np.array([e["z"] for e in ent], dtype=float)
        rel = np.array([e["rel"] for e in ent], dtype=float)
        if not z.size:
            continue
        out["quantities"][q] = {"n": int(z.size), "rms_z": float(np.sqrt(np.mean(z**2))),
                                "coverage95": float(np.mean(np.abs(z) <= 1.959964)),
                                "worst_abs_z": float(np.max(np.abs(z))),
                                "rms_rel_error": float(np.sqrt(np.mean(rel**2))),
                                "worst_abs_rel_error": float(np.max(np.abs(rel)))}
    qs = out["quantities"].values()
    out["calibrated"] = bool(qs) and all(0.5 <= v["rms_z"] <= 2.0 and v["coverage95"] >= 0.85 for v in qs)
    return out


def calibration_run(paper_seeds: list[int], random_seeds: list[int], formats: list[str], vels: list[str],
                    folder: Path) -> dict:
    """The EKF's calibration over distinct flights (``logpath`` flies each seed its own flight: per-seed dither)
    for every (vehicle kind, velocity mode): each seed written in ``formats[0]``, the first two seeds also in
    every other format (a few .bin / .ulg / pymavlink tlogs beside the tlogs)."""
    rows: list[dict] = []
    for vel in vels:
        for vehicle, seeds in (("paper", paper_seeds), ("random", random_seeds)):
            for i, s in enumerate(seeds):
                fmts = [formats[0]] + (list(formats[1:]) if i < 2 else [])
                for fmt in fmts:
                    try:
                        row = run_one(vehicle, s, fmt, vel, folder)
                    except Exception as e:  # recorded, not hidden
                        rows.append({"vehicle": vehicle, "seed": s, "format": fmt, "velocities": vel,
                                     "error": f"{type(e).__name__}: {e}"})
                        print("ERROR", rows[-1], flush=True)
                        continue
                    rows.append(row)
                    print(f"cal {vel:6s} {vehicle:6s} s{s:<3d} {fmt:14s} {row['status']:13s} "
                          + " ".join(f"{p} {100 * row['params'][p]['rel']:+.3f}% z{row['params'][p]['z']:+.2f}"
                                     for p in UNKNOWN) + f" {row['fit_wall_s']:.1f}s", flush=True)
    summ = {}
    order = {"tlog": 0, "tlog-pymavlink": 1, "ulg": 2, "bin": 3}
    dup: list[float] = []
    for vel in vels:
        for vehicle in ("paper", "random"):
            # each distinct flight once: DataFlash carries the tlog's flight and command levels (same layout)
            seen: dict = {}
            for r in sorted((r for r in rows if "error" not in r and r["vehicle"] == vehicle
                             and r["velocities"] == vel), key=lambda r: order.get(r["format"], 9)):
                key = (r["seed"], _flight_layout(vehicle, r["format"]))
                if key in seen:
                    dup += [abs(r["params"][p]["z"] - seen[key]["params"][p]["z"]) for p in UNKNOWN]
                    continue
                seen[key] = r
            if seen:
                summ[f"{vehicle}/{vel}"] = calibration_summary(list(seen.values()))
    return {"duplicate_flights_max_abs_dz": max(dup) if dup else None,
            "paper_seeds": paper_seeds, "random_seeds": random_seeds, "formats": formats,
            "note": "each seed flies its own flight (logpath flights='distinct': 0.3 % multisine dither, phases from "
                    "the seed); every seed in the first format, the first two seeds also in each other format; the "
                    "ULog and pymavlink cases fly a quad X (other flights), a DataFlash log repeats its tlog's "
                    "flight and is counted once; m and d given",
            "summaries": summ, "cases": rows}


# ------------------------------------------------------------------------------------------------ first fit
_FIRST_FIT = r"""
import time, sys
t0 = time.perf_counter()
sys.path.insert(0, {bench!r})
from quadflow.identify import ekf
import logpath
from pathlib import Path
t1 = time.perf_counter()
case = logpath.make_case(0, "tlog", Path({folder!r}))
from quadflow.pipeline import load_source
fl = load_source(case.path)[0]
t2 = time.perf_counter()
r = ekf.fit(fl, known={{"m": 0.65, "d": 0.165}})
t3 = time.perf_counter()
r2 = ekf.fit(fl, known={{"m": 0.65, "d": 0.165}})
t4 = time.perf_counter()
print("RESULT", t1 - t0, t3 - t2, t4 - t3, r.status)
"""


def first_fit_fresh_process(folder: Path) -> dict:
    """Time the first fit in fresh processes: with an empty cache folder (compiles and writes the cache), then
    a second process on that folder (loads it), then one on the default user cache folder."""
    out: dict = {}
    code = _FIRST_FIT.format(bench=str(ROOT / "benchmarks"), folder=str(folder))
    with tempfile.TemporaryDirectory(prefix="quadflow-cache-") as cache:
        runs = [("cold_cache", {"NUMBA_CACHE_DIR": cache}), ("warm_cache", {"NUMBA_CACHE_DIR": cache}),
                ("default_cache", {})]
        for name, extra in runs:
            env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "QUADFLOW_CACHE_DIR")}
            env.update(extra)
            w0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1800)
            wall = time.perf_counter() - w0
            line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT")]
            if p.returncode != 0 or not line:
                out[name] = {"error": (p.stderr or p.stdout)[-2000:]}
                continue
            _, imp, f1, f2, status = line[0].split()
            out[name] = {"import_s": float(imp), "first_fit_s": float(f1), "second_fit_s": float(f2),
                         "process_wall_s": wall, "status": status}
            print("first fit,", name, out[name], flush=True)
    return out


# ------------------------------------------------------------------------------------------------ speed
def speed_vs_filterpy(folder: Path, repeat: int) -> dict:
    from quadflow.pipeline import load_source

    case = logpath.make_case(0, "tlog", folder)
    fl = load_source(case.path)[0]
    pb, _ = ekf.adapt_noise(ekf.build_problem(fl, known={"m": 0.65, "d": 0.165}))
    speed: dict = {"n_steps": pb.Y.shape[0] - 1, "state_dim": int(pb.x0.size), "channels": len(pb.channels)}
    try:
        import filterpy
        speed["filterpy_version"] = filterpy.__version__
        have_fp = True
    except ImportError:
        have_fp = False
        speed["filterpy"] = "not installed"
    times: dict = {"numba": [], "numpy": [], "filterpy": []}
    outs = {}
    X_ref = None
    for _ in range(repeat):
        if ekf.HAVE_NUMBA:
            c0 = time.process_time()
            o = ekf.run_filter(pb, "numba", store=False)
            times["numba"].append((o.filter_s, time.process_time() - c0))
            outs["numba"] = o
        c0 = time.process_time()
        o = ekf.run_filter(pb, "numpy", store=False)
        times["numpy"].append((o.filter_s, time.process_time() - c0))
        outs["numpy"] = o
        if have_fp:
            c0 = time.process_time()
            X_ref, P_ref, ts = ekf.run_filterpy_reference(pb)
            times["filterpy"].append((ts, time.process_time() - c0))
    n = speed["n_steps"]
    for k, v in times.items():
        if v:
            speed[f"{k}_steps_per_s"] = n / min(a for a, _ in v)
            speed[f"{k}_steps_per_cpu_s"] = n / min(b for _, b in v)
    if have_fp:
        for k, o in outs.items():
            speed[f"max_abs_diff_{k}_vs_filterpy"] = {
                "final_log_params": float(np.max(np.abs(o.X[-1, 12:] - X_ref[-1, 12:]))),
                "state_trajectory": float(np.max(np.abs(o.X - X_ref))),
            }
            speed[f"speedup_{k}_vs_filterpy"] = speed[f"{k}_steps_per_cpu_s"] / speed["filterpy_steps_per_cpu_s"]
    print("speed", {k: (round(v, 1) if isinstance(v, float) else v) for k, v in speed.items()}, flush=True)
    return speed


# ------------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="paper-vehicle noise seeds 0..N-1")
    ap.add_argument("--random", default="0,1,5,7,8,10,12,17", help="random-vehicle seeds (logpath.random_vehicle)")
    ap.add_argument("--formats", default="tlog,bin,tlog-pymavlink,ulg")
    ap.add_argument("--velocities", default="noisy,smooth")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-first-fit", action="store_true", help="skip the fresh-process timing")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ekf.json")
    ap.add_argument("--calibration", action="store_true",
                    help="run only the calibration over distinct flights and merge it into --out (the other "
                         "sections of --out are kept)")
    ap.add_argument("--no-calibration", action="store_true", help="skip the calibration run")
    ap.add_argument("--cal-seeds", type=int, default=10, help="calibration: paper-vehicle seeds 0..N-1")
    ap.add_argument("--cal-random", default="0,1,2,3,4,5,6,7,8,9", help="calibration: random-vehicle seeds")
    ap.add_argument("--cal-formats", default="tlog,ulg,tlog-pymavlink,bin", help="calibration: first format for "
                    "every seed, the others for the first two seeds (.bin repeats the tlog's flight: compared, not "
                    "counted twice)")
    ap.add_argument("--resummarise", action="store_true",
                    help="recompute the summaries and the Markdown from the cases in --out (no fitting)")
    a = ap.parse_args(argv)
    if a.resummarise:
        o = json.loads(a.out.read_text())
        rows = o["cases"]
        for key in list(o["summaries"]):
            vehicle, fmt, vel = key.split("/")
            grp = [r for r in rows if "error" not in r and (r["vehicle"], r["format"], r["velocities"]) ==
                   (vehicle, fmt, vel)]
            o["summaries"][key] = summarise(grp, 1.0 if vehicle == "paper" else 2.0)
        o["pooled"] = pooled_summaries(rows, sorted({r["velocities"] for r in rows}))
        atomic_write_text(a.out, json.dumps(o, indent=1, default=float))
        atomic_write_text(a.out.with_suffix(".md"), _markdown(o))
        print(f"rewrote {a.out} and {a.out.with_suffix('.md')} from its {len(rows)} cases")
        return 0
    t_all = time.perf_counter()
    ekf.warm_up()
    cal_args = ([*range(a.cal_seeds)], [int(s) for s in a.cal_random.split(",") if s],
                [f for f in a.cal_formats.split(",") if f], [v for v in a.velocities.split(",") if v])
    if a.calibration:
        o = json.loads(a.out.read_text()) if a.out.exists() else {}
        with tempfile.TemporaryDirectory(prefix="bench-ekf-cal-") as tmp:
            cal = calibration_run(*cal_args, Path(tmp))
        cal["date"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        cal["total_s"] = time.perf_counter() - t_all
        o["calibration"] = cal
        o.setdefault("date", cal["date"])
        o.setdefault("machine", {"platform": platform.platform(), "note": "shared 2-core machine"})
        atomic_write_text(a.out, json.dumps(o, indent=1, default=float))
        atomic_write_text(a.out.with_suffix(".md"), _markdown(o))
        print(f"calibration merged into {a.out} and {a.out.with_suffix('.md')} in {cal['total_s']:.0f} s")
        return 0
    formats = [f for f in a.formats.split(",") if f]
    vels = [v for v in a.velocities.split(",") if v]
    rseeds = [int(s) for s in a.random.split(",") if s]
    out: dict = {
        "benchmark": "bench_ekf (log path)",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "note": "shared 2-core machine, loaded by other engineers' jobs: wall times are inflated; CPU "
                            "times are the process's own"},
        "numba": ekf.HAVE_NUMBA, "config": EKFConfig().to_dict(), "noise": dict(logpath.NOISY),
        "targets": {"rel": TARGET_REL, "state_mae": TARGET_MAE, "random_factor": 2.0,
                    "calibration": "RMS(error/sigma) in [0.5, 2], 95 % coverage >= 85 %"},
        "known": "m and d of the flown vehicle (known=)", "seeds": a.seeds, "random_seeds": rseeds,
    }
    try:
        import numba
        out["numba_version"] = numba.__version__
    except ImportError:
        pass
    rows: list[dict] = []
    summaries: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-ekf-") as tmp:
        folder = Path(tmp)
        if not a.no_first_fit:
            out["first_fit"] = first_fit_fresh_process(folder)
        for fmt in formats:
            for vel in vels:
                for vehicle, seeds, factor in (("paper", list(range(a.seeds)), 1.0), ("random", rseeds, 2.0)):
                    grp = []
                    for s in seeds:
                        try:
                            row = run_one(vehicle, s, fmt, vel, folder)
                        except Exception as e:  # a case that cannot be run is recorded, not hidden
                            row = {"vehicle": vehicle, "seed": s, "format": fmt, "velocities": vel,
                                   "error": f"{type(e).__name__}: {e}"}
                            print("ERROR", row, flush=True)
                            rows.append(row)
                            continue
                        rows.append(row)
                        grp.append(row)
                        print(f"{fmt:15s} {vel:6s} {vehicle:6s} s{s:<3d} {row['status']:13s} "
                              + " ".join(f"{p} {100 * row['params'][p]['rel']:+.3f}% z{row['params'][p]['z']:+.2f}"
                                         for p in UNKNOWN)
                              + f" mae {row['state_mae'].get('position_m', float('nan')):.4f}"
                                f"/{row['state_mae'].get('angle_rad', float('nan')):.5f}"
                              + f" {row['fit_wall_s']:.1f}s", flush=True)
                    if grp:
                        key = f"{vehicle}/{fmt}/{vel}"
                        summaries[key] = summarise(grp, factor)
                        sm = summaries[key]
                        print("==", key, {p: (round(100 * sm['params'][p]['rms_rel_error'], 3),
                                              round(sm['params'][p]['rms_z'], 2), sm['params'][p]['coverage95'])
                                          for p in UNKNOWN}, "targets", sm["check"]["targets_met"],
                              "calibrated", sm["check"]["calibrated"], flush=True)
        out["summaries"] = summaries
        out["pooled"] = pooled_summaries(rows, vels)
        out["cases"] = rows
        out["speed"] = speed_vs_filterpy(folder, a.repeat)
        if not a.no_calibration:
            out["calibration"] = calibration_run(*cal_args, folder)
    out["total_s"] = time.perf_counter() - t_all
    atomic_write_text(a.out, json.dumps(out, indent=1, default=float))
    atomic_write_text(a.out.with_suffix(".md"), _markdown(out))
    print(f"wrote {a.out} and {a.out.with_suffix('.md')} in {out['total_s']:.0f} s")
    return 0


def _pct(v: float) -> str:
    return "—" if not math.isfinite(v) else f"{100 * v:.3f} %"


def _markdown(o: dict) -> str:
    L = ["# EKF benchmark on the log path (benchmarks/bench_ekf.py)", "",
         f"{o['date']}; {o['machine']['note']}; numba {o.get('numba_version', 'not installed')}.", "",
         "Simulated paper missions written as logs, read back with `load_source`, fitted with m and d given "
         "(`known=`), noise from the reader; scored against the truth. Targets: paper vehicle Jx, Jy <= 0.5 %, "
         "Jz <= 1 %, b <= 0.05 %, k <= 1.5 %, smoothed states <= 5 mm / 1 mrad (random vehicles 2x); "
         "calibration RMS(error/sigma) in [0.5, 2] and 95 % coverage >= 85 %.", ""]
    for key, s in o.get("summaries", {}).items():
        L += [f"## {key} ({s['n']} flights; converged {s['converged_fraction']:.0%}; fit {s['fit_wall_s_mean']:.1f} s "
              f"wall, {s['fit_cpu_s_mean']:.1f} s CPU)", "",
              "| quantity | RMS rel. error | target | mean rel. error | mean rel. sigma | RMS error/sigma "
              "| 95 % coverage |",
              "|---|---|---|---|---|---|---|"]
        f = s["check"]["factor"]
        for p in UNKNOWN:
            q = s["params"][p]
            L.append(f"| {p} | {_pct(q['rms_rel_error'])} | {_pct(f * TARGET_REL[p])} | {_pct(q['mean_rel_error'])} | "
                     f"{_pct(q['mean_rel_std'])} | {q['rms_z']:.2f} | {q['coverage95']:.0%} |")
        for g in GROUP_NAMES:
            q = s["groups"][g]
            L.append(f"| {g} | {_pct(q['rms_rel_error'])} | | {_pct(q['mean_rel_error'])} | {_pct(q['mean_rel_std'])} "
                     f"| {q['rms_z']:.2f} | {q['coverage95']:.0%} |")
        L += ["", f"Smoothed-state MAE: {s['state_mae_position_m']:.4f} m (max {s['state_mae_position_m_max']:.4f}), "
              f"{s['state_mae_angle_rad']:.5f} rad (max {s['state_mae_angle_rad_max']:.5f}). "
              f"Targets met: {s['check']['targets_met']}; calibrated: {s['check']['calibrated']}; "
              f"sigma >= |error|/3 in every case: {s['check']['sigma_ge_third_error_all_cases']}. "
              f"Commands at the controller's clip on {max(s['clip_fraction']):.1%} of samples at most.", ""]
    if o.get("pooled"):
        L += ["## Pooled over formats, each distinct flight once", "",
              "| group | n | " + " | ".join(f"{p}: RMS err / RMS z / cover" for p in UNKNOWN) + " |",
              "|---|---|" + "---|" * len(UNKNOWN)]
        for key, s in o["pooled"].items():
            L.append(f"| {key} | {s['n']} | " + " | ".join(
                f"{_pct(s['params'][p]['rms_rel_error'])} / {s['params'][p]['rms_z']:.2f} / "
                f"{s['params'][p]['coverage95']:.0%}" for p in UNKNOWN) + " |")
        L.append("")
    cal = o.get("calibration")
    if cal:
        L += [f"## Calibration over distinct flights ({cal.get('date', o['date'])})", "",
              f"{cal['note']}. Paper seeds {cal['paper_seeds']}, random vehicles {cal['random_seeds']}, formats "
              f"{', '.join(cal['formats'])}. Target: RMS(error/sigma) in [0.5, 2] and 95 % coverage >= 85 % for "
              "every reported quantity.", "",
              "| vehicle/velocities | n | converged | quantity | RMS z | 95 % coverage | worst abs z "
              "| RMS rel. error | worst rel. error |", "|---|---|---|---|---|---|---|---|---|"]
        for key, s in cal["summaries"].items():
            first = True
            for q, v in s["quantities"].items():
                head = f"| {key} | {s['n']} | {s['converged']}/{s['n']} |" if first else "| | | |"
                first = False
                L.append(f"{head} {q} | {v['rms_z']:.2f} | {v['coverage95']:.0%} | {v['worst_abs_z']:.2f} | "
                         f"{_pct(v['rms_rel_error'])} | {_pct(v['worst_abs_rel_error'])} |")
        if cal.get("duplicate_flights_max_abs_dz") is not None:
            L += ["", "The same flight as DataFlash and as tlog: largest difference of error/sigma "
                  f"{cal['duplicate_flights_max_abs_dz']:.2g}."]
        L += ["", "Calibrated (every quantity within the target): " + ", ".join(
            f"{k} {s['calibrated']}" for k, s in cal["summaries"].items()) + ".", ""]
    ff = o.get("first_fit")
    if ff:
        L += ["## First fit in a fresh process (15 s paper tlog, m and d known)", "",
              "| process | import [s] | first fit [s] | second fit [s] |", "|---|---|---|---|"]
        for k, v in ff.items():
            if "error" in v:
                L.append(f"| {k} | error | | |")
            else:
                L.append(f"| {k} | {v['import_s']:.1f} | {v['first_fit_s']:.1f} | {v['second_fit_s']:.1f} |")
        L.append("")
    s = o.get("speed")
    if not s:
        return "\n".join(L)
    L += [f"## Filter speed ({s['n_steps']} steps, {s['state_dim']} states, {s['channels']} channels; best of N, "
          "CPU time)", ""]
    for k in ("numba", "numpy", "filterpy"):
        if f"{k}_steps_per_cpu_s" in s:
            L.append(f"- {k}: {s[f'{k}_steps_per_cpu_s']:.0f} steps per CPU second"
                     + (f" ({s[f'speedup_{k}_vs_filterpy']:.1f}x filterpy; max |diff| final log-params "
                        f"{s[f'max_abs_diff_{k}_vs_filterpy']['final_log_params']:.1e})"
                        if f"speedup_{k}_vs_filterpy" in s else ""))
    L.append("")
    return "\n".join(L)


if __name__ == "__main__":
    raise SystemExit(main())
