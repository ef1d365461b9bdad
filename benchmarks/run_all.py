"""Run every benchmark and regenerate the numbers the README quotes: ``benchmarks/RESULTS.json`` and ``RESULTS.md``.

Usage::

    python benchmarks/run_all.py                      # quick budget (about an hour on the shared 2-core machine)
    python benchmarks/run_all.py --budget full        # every seed and vehicle, the PINN at 240 s, 4x DeepXDE budgets
    python benchmarks/run_all.py --only filterpy,scaling   # rerun some benchmarks, keep the others' result files
    python benchmarks/run_all.py --collect-only       # rebuild RESULTS.* and the README section from results/
    python benchmarks/run_all.py --collect-only --write-readme   # ... and put the section into README.md

Each benchmark (:data:`BENCHES`, in dependency order) runs in its own process (``nice``), writes its own
``benchmarks/results/<name>.json`` and ``.md``; this script then reads them all and writes ``RESULTS.json``
(machine, versions, date, git commit, budget, each benchmark's command, time and exit code, its result's date and
budget, the headline figures), ``RESULTS.md`` and ``README_results_section.md`` (the README's results section,
rendered from ``RESULTS.json`` by :func:`render_readme_section`; ``tests/test_results_readme.py`` checks that the
README holds exactly it between ``<!-- results:begin -->`` and ``<!-- results:end -->``, and ``--write-readme``
puts it there). A missing result, or one whose JSON lacks a field, renders as "not run". DeepXDE and filterpy are
benchmark-only dependencies: ``pip install -e ".[bench]"``.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from benchutil import git_commit, machine, write_atomic  # noqa: E402

RES = HERE / "results"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


@dataclass(frozen=True)
class Bench:
    """One benchmark: its script, its arguments per budget, the result file it writes (in ``results/``), the label
    its :data:`SKIPPED_IN_QUICK` line begins with, the JSON section that holds its own date when the run merges
    into an older file (``bench_ekf.py --calibration``), and the time it takes (from its recorded results)."""

    script: str
    args: dict[str, list[str]]
    result: str
    label: str
    expected: str
    section: str | None = None


_CAL_RANDOM_FULL = ",".join(str(i) for i in range(30))
_PINN_CAL = ["--no-known", "--vehicle-seeds", "", "--saturating-seeds", "", "--smooth", "0"]
# In dependency order: output_error reads log_path's rows; the FMU is built (bench_fmu) before cosim flies it.
# Expected times: the recorded results' (or the last run_all's elapsed_s) on the shared 2-core machine (load 2-6);
# the new entries' quick budgets add about 25 min.
BENCHES: dict[str, Bench] = {
    "log_path": Bench("bench_log_path.py", {"quick": ["--budget", "quick"], "full": ["--budget", "full"]},
                      "log_path.json", "log path", "quick: not recorded; full 33 min (1974 s)"),
    "output_error": Bench("bench_output_error.py", {"quick": ["--seeds", "2", "--vehicles", "1"],
                                                    "full": ["--seeds", "10", "--vehicles", "5"]},
                          "output_error.json", "output error", "quick 13 s; full: not recorded"),
    "filterpy": Bench("bench_peer_filterpy.py", {"quick": ["--repeat", "3"], "full": ["--repeat", "5"]},
                      "peer_filterpy.json", "filterpy", "quick 16 s; full: not recorded"),
    "deepxde": Bench("bench_peer_deepxde.py", {"quick": ["--seeds", "1", "--budget-factor", "1"],
                                               "full": ["--seeds", "3", "--budget-factor", "1,4"]},
                     "peer_deepxde.json", "DeepXDE", "quick 103 s; full: not recorded"),
    "scaling": Bench("bench_scaling.py", {"quick": ["--pinn-max-s", "15"], "full": ["--pinn-max-s", "240"]},
                     "scaling.json", "scaling", "quick 174 s; full: not recorded"),
    "paper_config": Bench("bench_paper_config.py", {"quick": ["--seeds", "1", "--no-default"],
                                                    "full": ["--seeds", "3"]},
                          "paper_config.json", "paper configuration", "quick 672 s; full: not recorded"),
    # recorded: 6 logs x 3 repeats, 31 s of reading (best 0.06-3.0 s per log)
    "read": Bench("bench_read.py", {"quick": ["--repeat", "1"], "full": ["--repeat", "3"]}, "read.json", "read",
                  "quick ~20 s; full ~45 s"),
    # recorded: build 0.7 s, 100000 raw steps at 288000/s, a closed-loop fly(): seconds
    "fmu": Bench("bench_fmu.py", {"quick": ["--steps", "20000", "--repeats", "2"], "full": []}, "fmu.json", "FMU",
                 "quick ~15 s; full ~30 s"),
    # recorded: 5 repeats of 6000 FMU steps (0.05-0.06 s each) + the python plant (0.22 s each)
    "cosim": Bench("bench_cosim.py", {"quick": ["--repeat", "2"], "full": ["--repeat", "5"]}, "cosim.json",
                   "co-simulation", "quick ~15 s; full ~30 s"),
    # recorded: 2 rounds x 4 modes, 39-265 s per mode (8 fleet logs, lsq + ekf)
    "batch": Bench("bench_batch.py", {"quick": ["--modes", "serial,pool2", "--repeat", "1"], "full": []},
                   "batch.json", "batch", "quick ~3 min; full ~13 min"),
    # recorded: 4 identified segments, lsq 0.2-0.5 s, ekf 0.2-0.9 s, pinn 57-95 s each; reading ~10 s
    "real_logs": Bench("bench_real_logs.py", {"quick": ["--methods", "lsq,ekf"], "full": ["--methods", "lsq,ekf,pinn"]},
                       "real_logs.json", "real logs", "quick ~1 min; full ~7 min"),
    # recorded: 8 flights (4 seeds x RCOU 10 / 50 Hz), ~5 s of fitting each, flying 40 s each
    "sim_rotation": Bench("bench_sim_rotation.py", {"quick": ["--quick"], "full": []}, "sim_rotation.json",
                          "sim rotation", "quick ~2 min; full ~4 min"),
    # recorded: 11 segments of the shared logs (96 s) + 19 fleet segments (76 s); no arguments
    "real_rotation": Bench("bench_real_rotation.py", {"quick": [], "full": []}, "real_rotation.json",
                           "real rotation", "~4 min"),
    # recorded (full): 40 paper + 30 random seeds, 164 cases in 298 s; quick: the defaults (10 + 10)
    "ekf": Bench("bench_ekf.py", {"quick": ["--calibration"],
                                  "full": ["--calibration", "--cal-seeds", "40", "--cal-random", _CAL_RANDOM_FULL]},
                 "ekf.json", "EKF calibration", "quick ~2 min; full ~5 min", section="calibration"),
    # recorded (full): 20 paper + 20 random seeds x noisy / smooth, 32 stress and 15 noise-free logs, 0.09 s per fit
    "lsq": Bench("bench_lsq.py", {"quick": ["--paper", "5", "--random", "5", "--stress", "0", "--states", "5"],
                                  "full": ["--paper", "20", "--random", "20"]},
                 "lsq.json", "least squares", "quick ~2 min; full ~8 min"),
    # recorded (full): 6 full fits + 60 stage-only calibration flights in 464 s (~4 s per stage-only flight)
    "pinn": Bench("bench_pinn.py", {"quick": ["--seeds", "0", *_PINN_CAL, "--calibration", "10,5,5"],
                                    "full": ["--seeds", "6", *_PINN_CAL, "--calibration", "30,15,15"]},
                  "pinn.json", "PINN calibration", "quick ~2 min; full ~8 min"),
    # recorded: 34 s (FMU flight, EKF 0.5 s, PINN 32 s)
    "paper_tables": Bench("bench_paper_tables.py", {"quick": [], "full": []}, "paper_tables.json", "paper tables",
                          "~1 min"),
    # measured: lsq cold 61 s / warm 13 s wall; EKF and PINN cold compiles add minutes
    "end_to_end": Bench("bench_end_to_end.py", {"quick": ["--repeat", "1"], "full": ["--repeat", "2"]},
                        "end_to_end.json", "end to end", "quick ~7 min; full ~9 min"),
}
SKIPPED_IN_QUICK = [
    "log path: 2 paper seeds + 1 random vehicle (tlog) + 1 DataFlash log, noisy velocities only (full: 10 seeds, "
    "5 vehicles, four formats, noisy and smooth velocities)",
    "output error / bound: 2 paper seeds + 1 vehicle (full: 10 + 5)",
    "DeepXDE: 1 seed, equal budget only (full: 3 seeds, also 4x quadflow's wall time)",
    "scaling: the PINN on the 60 s and 240 s records at 100 Hz (it runs on 15 s and on the 10 Hz / 1 Hz logs)",
    "paper configuration: 1 seed, without the default configuration beside it (full: 3 seeds, both)",
    "read: 1 repeat per log (full: best of 3)",
    "FMU: 20000 raw steps, best of 2 (full: 100000, best of 3)",
    "co-simulation: best of 2 (full: best of 5)",
    "batch: serial and 2 local workers, 1 round (full: also 1 worker and Dask, 2 rounds)",
    "real logs: least squares and EKF only (full: also the PINN)",
    "sim rotation: 2 seeds per motor rate (full: 4)",
    "EKF calibration: 10 paper + 10 random seeds (full: 40 + 30)",
    "least squares: 5 paper + 5 random seeds per velocity mode, no stress variants, 5 noise-free logs (full: 20 + 20, "
    "32 stress flights, 15 noise-free logs)",
    "PINN calibration: 10 + 5 + 5 stage-only flights, no full fit beside them (full: 30 + 15 + 15, 6 full fits)",
    "end to end: 1 warm run per command (full: 2)",
]
LABELS = {name: b.label for name, b in BENCHES.items()}
"""How each benchmark's line in :data:`SKIPPED_IN_QUICK` begins."""
VERSIONS = ("quadflow", "numpy", "scipy", "torch", "numba", "filterpy", "deepxde", "pandas", "pymavlink")


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for p in VERSIONS:
        try:
            out[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            out[p] = None
    return out


def run_bench(name: str, budget: str) -> dict[str, Any]:
    bench = BENCHES[name]
    args = bench.args[budget]
    cmd = [sys.executable, str(HERE / bench.script), *args]
    env = dict(os.environ, DDE_BACKEND="pytorch")
    print(f"== {name}: {shlex.join(cmd[1:])}  (expected: {bench.expected})", flush=True)
    t0 = time.perf_counter()
    log = RES / f"{name}.log"
    RES.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        p = subprocess.run(["nice", "-n", "5", *cmd], cwd=HERE.parent, env=env, stdout=fh, stderr=subprocess.STDOUT)
    el = time.perf_counter() - t0
    print(f"   {name}: exit {p.returncode} in {el:.0f} s (log {log.relative_to(HERE.parent)})", flush=True)
    return {"command": shlex.join(["python", f"benchmarks/{bench.script}", *args]), "exit_code": p.returncode,
            "elapsed_s": el, "log": str(log.relative_to(HERE.parent)), "budget": budget}


# ---------------------------------------------------------------------------------------------- headline figures
def _load(name: str) -> dict[str, Any] | None:
    p = RES / BENCHES[name].result
    if not p.exists():
        return None
    try:
        r = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return r if isinstance(r, dict) else None


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else float(f"{x:.{nd}g}")


def _pct(x: float | None) -> float | None:
    return None if x is None else _r(100 * x)


def _rng(xs: Any, scale: float = 1.0) -> list[float | None]:
    v = [scale * x for x in xs if isinstance(x, (int, float))]
    return [_r(min(v)), _r(max(v))] if v else [None, None]


GROUPS = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz", "Jz_over_Jx")
PARAMS = ("Jx", "Jy", "Jz", "b", "k")
TORQUE = ("db_over_Jx", "db_over_Jy", "k_over_Jz")
LP_QUANTS = {"lsq": GROUPS, "ekf": PARAMS, "pinn": (*GROUPS, "Jz", "k")}
"""The quantities the log-path table lists per method: what each reports (least squares and the PINN the groups,
told nothing; the EKF the parameters, m and d given; the PINN's Jz and k follow from its groups with m, d)."""


def _h_log_path(lp: dict[str, Any]) -> dict[str, Any]:
    S = lp.get("summary") or {}
    rows = lp.get("rows") or []
    checks = lp.get("checks") or []
    out: dict[str, Any] = {"budget": lp.get("budget"), "n_logs": lp.get("n_cases"), "n_fits": len(rows),
                           "n_converged": sum(r.get("status") == "converged" for r in rows),
                           "targets_met": sum(" meets " in c for c in checks),
                           "targets_missed": sum("MISSES" in c for c in checks),
                           "calibration_off": sum("calibration OFF" in c for c in checks), "methods": {}}
    for m in lp.get("methods") or []:
        qs = LP_QUANTS.get(m, GROUPS)

        def part(vel: str, veh: str, qs: tuple[str, ...] = qs, m: str = m) -> dict[str, Any] | None:
            s = S.get(f"{m}|{vel}|{veh}")
            if not s:
                return None
            q = {k: v for k, v in (s.get("quantities") or {}).items() if k in qs}
            pos, ang = s.get("state_mae_pos_max"), s.get("state_mae_ang_max")
            return {"n": s.get("n"), "rms_pct": {k: _pct(v.get("rms_rel")) for k, v in q.items()},
                    "rms_z": _rng(v.get("rms_z") for v in q.values()),
                    "coverage_pct": _rng((v.get("coverage95") for v in q.values()), 100),
                    "coverage_below_85_pct": {k: _pct(v["coverage95"]) for k, v in q.items()
                                              if (v.get("coverage95") or 1.0) < 0.85},
                    "state_pos_mm": None if pos is None else _r(1000 * pos),
                    "state_ang_mrad": None if ang is None else _r(1000 * ang),
                    "time_mean_s": _r(s.get("time_mean_s"))}

        d = {f"{veh}_{vel}": part(vel, veh) for vel in ("noisy", "smooth") for veh in ("paper", "random")}
        out["methods"][m] = d
    return out


def _h_calibration(ekf: dict[str, Any] | None, lsq: dict[str, Any] | None,
                   pinn: dict[str, Any] | None) -> dict[str, Any]:
    """Per calibration set: flights, RMS error/sigma range and 95 % coverage range over its quantities."""
    out: dict[str, Any] = {}

    def row(n: Any, qs: dict[str, Any], zkey: str, ckey: str, date: Any) -> dict[str, Any]:
        return {"n": n, "rms_z": _rng(q.get(zkey) for q in qs.values() if isinstance(q, dict)),
                "coverage_pct": _rng((q.get(ckey) for q in qs.values() if isinstance(q, dict)), 100), "date": date}

    cal = (ekf or {}).get("calibration")
    if cal:
        out["ekf"] = {k: row(s.get("n"), s.get("quantities") or {}, "rms_z", "coverage95", cal.get("date"))
                      for k, s in (cal.get("summaries") or {}).items()}
    if lsq and lsq.get("summary"):
        sets = {"all flights": (lsq.get("summary") or {}).get("all (brief)"),
                "noise-free logs": (lsq.get("summary_stress") or {}).get("states (all)")}
        out["lsq"] = {k: row(s.get("n"), {g: s.get(g) for g in GROUPS}, "rms_z", "coverage_95", lsq.get("date"))
                      for k, s in sets.items() if s}
    agg = ((pinn or {}).get("calibration") or {}).get("aggregate")
    if agg:
        out["pinn"] = {k: row(s.get("n"), s.get("groups") or {}, "rms_z", "coverage95", (pinn or {}).get("date_utc"))
                       for k, s in agg.items()}
    return out


def _h_real_logs(rl: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"date": rl.get("date"), "methods": rl.get("methods"), "logs": []}
    for row in rl.get("rows") or []:
        ms = row.get("methods") or {}
        if not ms:
            continue
        e: dict[str, Any] = {"log": row.get("log"), "segment": row.get("segment"),
                             "identified_s": _r(row.get("identified_s") or row.get("duration_s"))}
        for m, v in ms.items():
            gr = v.get("groups") or {}
            e[m] = {"status": v.get("status"),
                    "hover_vs_autopilot_pct": {k: _pct(x) for k, x in (v.get("hover_vs_refs") or {}).items()},
                    "torque_sigma_pct": _rng(((gr.get(g) or {}).get("rel_std") for g in TORQUE), 100),
                    "torque_statuses": sorted({(gr.get(g) or {}).get("status") or "—" for g in TORQUE})}
        out["logs"].append(e)
    return out


def _h_real_rotation(rr: dict[str, Any]) -> dict[str, Any]:
    def seg(x: dict[str, Any]) -> dict[str, Any]:
        bp = x.get("best_possible_ratio") or {}
        cl = x.get("closed_loop") or {}
        gr = x.get("groups") or {}
        return {"log": x.get("log"), "segment": x.get("segment"), "status": x.get("status"),
                "ratio_0_1s": [_r(v, 2) for v in ((x.get("prediction") or {}).get("0.1s") or {}).get("ratio") or []],
                "ratio_0_1s_smoothed": [_r(v, 2) for v in (x.get("prediction_smoothed") or {}).get("0.1s") or []],
                "best_possible_0_1s": _rng((bp.get(a) or {}).get("ratio") for a in ("roll", "pitch", "yaw")),
                "corr_command_rate": _rng((cl.get(a) or {}).get("corr_regressor_rate") for a in ("roll", "pitch")),
                "explained_pct": _rng(((x.get("r2_in_band") or {}).get(a) for a in ("roll", "pitch", "yaw")), 100),
                "torque_identified": sum((gr.get(g) or {}).get("status") == "identified" for g in TORQUE),
                "db_over_Jx": _r((gr.get("db_over_Jx") or {}).get("value")),
                "db_over_Jx_sigma_pct": _pct((gr.get("db_over_Jx") or {}).get("rel_std"))}

    fleet = rr.get("fleet") or []
    bm = (((rr.get("fleet_consistency") or {}).get("groups") or {}).get("b_over_m") or {}).get("all") or {}
    return {"date": rr.get("date"), "logs": [seg(x) for x in rr.get("logs") or []],
            "fleet": {"segments": len(fleet),
                      "torque_identified": sum(seg(x)["torque_identified"] for x in fleet),
                      "b_over_m_spread_pct": _pct(bm.get("rel_spread")),
                      "b_over_m_median_sigma_pct": _pct(bm.get("median_rel_std"))}}


def _h_sim_rotation(sr: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"date": sr.get("date"), "sets": {}}
    for k, s in (sr.get("summary") or {}).items():
        def within(g: str, s: dict[str, Any] = s) -> int | None:
            v = (s.get(g) or {}).get("within_tol")
            try:
                return int(str(v))
            except (TypeError, ValueError):
                return None

        out["sets"][k] = {"n": s.get("n"), "db_over_Jx_within": within("db_over_Jx"),
                          "db_over_Jy_within": within("db_over_Jy"), "k_over_Jz_within": within("k_over_Jz"),
                          "k_over_Jz_max_err_pct": _pct((s.get("k_over_Jz") or {}).get("max_abs_rel_err")),
                          "lag_within": s.get("lag_within_20pct"), "delay_within": s.get("delay_within_20pct"),
                          "min_ratio_0_1s": _r(s.get("min_ratio_0.1s_roll_pitch"))}
    sets = out["sets"].values()
    if sets:
        out["roll_pitch_within"] = sum((v["db_over_Jx_within"] or 0) + (v["db_over_Jy_within"] or 0) for v in sets)
        out["roll_pitch_fits"] = sum(2 * (v["n"] or 0) for v in sets)
        out["k_over_Jz_max_err_pct"] = _rng(v["k_over_Jz_max_err_pct"] for v in sets)[1]
        out["lag_delay_within"] = sum((v["lag_within"] or 0) + (v["delay_within"] or 0) for v in sets)
        out["lag_delay_fits"] = sum(2 * (v["n"] or 0) for v in sets)
    return out


def _h_read(rd: dict[str, Any]) -> dict[str, Any]:
    return {"date": rd.get("date_utc") or rd.get("date"),
            "load": _r((rd.get("load_average_before") or [None])[0], 2),
            "logs": {x.get("file"): {"size_MB": _r(x.get("size_MB")), "best_s": _r(x.get("best_s")),
                                     "MB_per_s": _r(x.get("MB_per_s"))} for x in rd.get("results") or []}}


def _h_cosim(co: dict[str, Any] | None, fmu: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if co:
        out["date"] = co.get("date_utc") or co.get("date")
        for k in ("fmu_plant_default_1ms_substeps", "fmu_plant_1_substep", "python_plant", "null_plant"):
            if isinstance(co.get(k), dict):
                out[k] = _r(co[k].get("steps_per_s"))
        out["controller_us"] = _r((co.get("controller") or {}).get("us_per_call"))
    if fmu:
        steps = fmu.get("fmu_step") or []
        out["fmu_date"] = fmu.get("date_utc") or fmu.get("date")
        out["fmu_raw_steps_per_s"] = _r(max((x.get("steps_per_s") or 0) for x in steps)) if steps else None
        out["fmu_build_s"] = _r((fmu.get("build") or {}).get("build_s_best"))
        out["fmu_closed_loop_steps_per_s"] = _r((fmu.get("closed_loop_fly") or {}).get("steps_per_s"))
    return out


def _h_batch(b: dict[str, Any]) -> dict[str, Any]:
    cmp = b.get("comparisons") or {}
    return {"date": b.get("date_utc") or b.get("date"), "load": _r((b.get("load_average_before") or [None])[0], 2),
            "modes": {x.get("mode"): {"wall_s": _r(x.get("wall_s")), "missions_per_min": _r(x.get("missions_per_min")),
                                      "missions": x.get("missions")} for x in b.get("best") or []},
            "speedup_pool2_over_serial": _r(cmp.get("speedup_pool2_over_serial")),
            "dask_equals_pool": (cmp.get("dask2_equals_pool2") or {}).get("equal")}


def _h_end_to_end(e: dict[str, Any]) -> dict[str, Any]:
    def first(rows: Any, key: str) -> float | None:
        v = [r.get(key) for r in rows or [] if isinstance(r.get(key), (int, float))]
        return _r(min(v)) if v else None

    out: dict[str, Any] = {"date": e.get("date"), "pinn": (e.get("args") or {}).get("pinn"),
                           "import_s": first(e.get("import"), "import_s"),
                           "import_wall_s": first(e.get("import"), "wall_s"),
                           "info_wall_s": first(e.get("info"), "wall_s"),
                           "identify": {}}
    for m, d in (e.get("identify") or {}).items():
        runs = d.get("runs") or []
        cold = [r for r in runs if r.get("cache") == "cold"]
        warm = [r for r in runs if r.get("cache") == "warm"]
        out["identify"][m] = {"cold_wall_s": first(cold, "wall_s"), "cold_fit_s": first(cold, "fit_s"),
                              "warm_wall_s": first(warm, "wall_s"), "warm_fit_s": first(warm, "fit_s"),
                              "load": _r(max((r.get("load_1min_before") or 0) for r in runs), 2) if runs else None,
                              "ok": all(r.get("exit_code") == 0 for r in runs)}
    return out


def _h_paper_tables(pt: dict[str, Any]) -> dict[str, Any]:
    ours = pt.get("ours") or {}
    return {"date": pt.get("date"), "ours": {m.lower(): {v: _r(t.get("MAE")) for v, t in tab.items()}
                                             for m, tab in ours.items()},
            "paper": {m: {v: _r(((pt.get("paper") or {}).get(v) or {}).get(m, {}).get("MAE"))
                          for v in (pt.get("paper") or {})}
                      for m in next(iter((pt.get("paper") or {}).values()), {})},
            "fit_s": {m: _r(t) for m, t in (pt.get("fit_s") or {}).items()}, "status": pt.get("status")}


def _h_peers(res: dict[str, Any]) -> dict[str, Any]:
    """The peers, the bound, the scaling and the paper configuration (the first six benchmarks)."""
    h: dict[str, Any] = {}
    d = res.get("deepxde")
    if d:
        for s in d["summary"].values():
            if s["budget_factor"] != 1:
                continue
            h[f"deepxde_{s['window']}"] = {
                "quadflow_worst_group_pct": _r(100 * s["quadflow"]["worst_group_rms_rel"]),
                "deepxde_worst_group_pct": _r(100 * s["deepxde"]["worst_group_rms_rel"]),
                "error_ratio_ours_over_peer": _r(s["quadflow"]["worst_group_rms_rel"]
                                                 / s["deepxde"]["worst_group_rms_rel"]),
                "quadflow_position_mm": _r(1000 * s["quadflow"]["mae_position_m"]),
                "deepxde_position_mm": _r(1000 * s["deepxde"]["mae_position_m"]),
                "position_ratio_ours_over_peer": _r(s["quadflow"]["mae_position_m"] / s["deepxde"]["mae_position_m"]),
                "wall_s": _r(s["quadflow"]["wall_s"]), "n": s["n"]}
    f = res.get("filterpy")
    if f:
        fl = f["result"]["filters"]
        h["filterpy"] = {k: {"steps_per_cpu_s": _r(v["steps_per_cpu_s"]),
                             "ratio_over_filterpy": _r(v["speed_vs_filterpy_native"]),
                             "max_final_diff_vs_numba": _r(v["max_abs_diff_final_logparams_vs_numba"], 2)}
                         for k, v in fl.items()}
    o = res.get("output_error")
    if o and "paper" in o["summary"]:
        s = o["summary"]["paper"]
        h["crb"] = {"n": s["n"], "crb_3s_pct": {g: _r(100 * v) for g, v in s["crb_3s"].items()}, "methods": {}}
        for m, q in s["methods"].items():
            xs = [v for v in q["x_crb_3s"].values() if v is not None]
            xr = [v for v in q["x_crb_record"].values() if v is not None]
            h["crb"]["methods"][m] = {"n": q["n"], "x_crb_3s_min": _r(min(xs)) if xs else None,
                                      "x_crb_3s_max": _r(max(xs)) if xs else None,
                                      "x_crb_record_max": _r(max(xr)) if xr else None}
    pc = res.get("paper_config")
    if pc:
        if pc.get("paper_network_summary"):
            q = pc["paper_network_summary"]["paper"]
            h["paper_network"] = {"n": q["n"], "worst_pct": _r(100 * q["worst_rms_rel"]),
                                  "networks_alone_worst_pct": _r(100 * q["worst_rms_rel_networks_alone"]),
                                  "position_mm": _r(1000 * q["mae_position_m"]), "wall_s": _r(q["wall_s"])}
        if pc.get("tables"):
            t = pc["tables"]
            h["tables_mae"] = {"ours": {m: {v: _r(t["ours"][m][v]["MAE"]) for v in t["ours"][m]} for m in t["ours"]},
                               "paper": {m: {v: _r(t["paper"][m][v]["MAE"]) for v in t["paper"][m]}
                                         for m in t["paper"]}}
    sc = res.get("scaling")
    if sc:
        tab: dict[str, dict[str, Any]] = {}
        for r in sc["rows"]:
            if r.get("method") in ("write+read",) or r.get("sparse"):
                continue
            if r.get("fraction", 1.0) != 1.0:
                key = f"{r['length_s']:g} s, log at {100 * r['fraction']:g} Hz"
            else:
                key = f"{r['length_s']:g} s"
            if "error" in r or r.get("worst_abs_rel") is None and r["method"] != "crb":
                tab.setdefault(key, {})[r["method"]] = {"failed": True}
            elif r["method"] == "crb":
                tab.setdefault(key, {})["crb_worst_pct"] = _r(100 * max(r["crb_rel"].values()))
            else:
                tab.setdefault(key, {})[r["method"]] = {
                    "worst_pct": _r(100 * r["worst_abs_rel"]) if r.get("worst_abs_rel") is not None else None,
                    "wall_s": _r(r["wall_s"])}
        h["scaling"] = tab
    # the settings the section names in words (the paper's table numbers, its network, the tables run's noise):
    # recorded here so that every figure in the README section is in RESULTS.json
    from quadflow.identify.pinn import PINNConfig
    from quadflow.sources.cosim import DEFAULT_NOISE

    paper_cfg = PINNConfig.paper()
    h["setup"] = {"paper_tables": [2, 7], "paper_network": {"layers": paper_cfg.layers, "hidden": paper_cfg.hidden},
                  "tables_noise": {"position_m": DEFAULT_NOISE["x"], "angle_rad": DEFAULT_NOISE["phi"]},
                  # the calibration criterion the README names (DESIGN.md; the benches' own check)
                  "calibration_band": [0.5, 2], "coverage_min_pct": 85,
                  # bench_sim_rotation.py's tolerances (its TOL: groups 5 %, k/Jz 10 %; lag and delay 20 %)
                  "sim_rotation_tol_pct": {"groups": 5, "k_over_Jz": 10, "lag_delay": 20},
                  "end_to_end_log_s": 15, "rotation_horizon_s": 0.1}
    return h


_ERRORS = (KeyError, TypeError, ValueError, AttributeError, IndexError, ZeroDivisionError)


def headline(res: dict[str, Any]) -> dict[str, Any]:
    """The figures the README section quotes, rounded as printed (3 significant digits). A result whose JSON lacks
    a field the extraction needs is recorded under ``headline_errors`` (and renders as "not run"), not raised."""
    errors: dict[str, str] = {}
    h: dict[str, Any] = {}
    try:
        h.update(_h_peers(res))
    except _ERRORS as e:
        errors["peers"] = f"{type(e).__name__}: {e}"
    parts: dict[str, tuple[Any, ...]] = {
        "log_path": (_h_log_path, "log_path"), "real_logs": (_h_real_logs, "real_logs"),
        "real_rotation": (_h_real_rotation, "real_rotation"), "sim_rotation": (_h_sim_rotation, "sim_rotation"),
        "read": (_h_read, "read"), "batch": (_h_batch, "batch"), "end_to_end": (_h_end_to_end, "end_to_end"),
        "paper_tables": (_h_paper_tables, "paper_tables")}
    for key, (fn, name) in parts.items():
        if res.get(name):
            try:
                h[key] = fn(res[name])
            except _ERRORS as e:
                errors[key] = f"{type(e).__name__}: {e}"
    if res.get("cosim") or res.get("fmu"):
        try:
            h["cosim"] = _h_cosim(res.get("cosim"), res.get("fmu"))
        except _ERRORS as e:
            errors["cosim"] = f"{type(e).__name__}: {e}"
    if res.get("ekf") or res.get("lsq") or res.get("pinn"):
        try:
            h["calibration"] = _h_calibration(res.get("ekf"), res.get("lsq"), res.get("pinn"))
        except _ERRORS as e:
            errors["calibration"] = f"{type(e).__name__}: {e}"
    if errors:
        h["headline_errors"] = errors
    return h


# ---------------------------------------------------------------------------------------------- rendering
def _f(x: Any) -> str:
    if x is None:
        return "—"
    if isinstance(x, float) and x == int(x) and abs(x) < 1e6:
        return f"{int(x)}"
    return f"{x:g}" if isinstance(x, float) else str(x)


NOT_RUN = "not run"
QLABEL = {"b_over_m": "b/m", "db_over_Jx": "d·b/Jx", "db_over_Jy": "d·b/Jy", "k_over_Jz": "k/Jz",
          "Jz_over_Jx": "Jz/Jx"}


def _src(R: dict[str, Any], *names: str) -> str:
    """Where a part's figures come from: each benchmark's script, its result's date and budget."""
    out = []
    for n in names:
        b = (R.get("benchmarks") or {}).get(n) or {}
        date = b.get("result_date")
        what = (NOT_RUN if not date or not b.get("result") else
                f"{str(date)[:10]}, budget {b.get('result_budget') or 'not recorded'}")
        out.append(f"`{BENCHES[n].script if n in BENCHES else n}` {what}")
    return "; ".join(out)


def _rg(r: Any, unit: str = "") -> str:
    """A [lo, hi] range as printed: ``lo–hi unit`` (one figure when equal), ``—`` when absent."""
    if not r or r[0] is None:
        return "—"
    lo, hi = _f(r[0]), _f(r[1])
    sep = " to " if r[0] < 0 else "–"
    return (lo if lo == hi else f"{lo}{sep}{hi}") + (f" {unit}" if unit else "")


def _render_log_path(R: dict[str, Any]) -> list[str]:
    lp = R["headline"].get("log_path")
    L = ["### On the user's path", "", "Simulated flights (the paper mission on the Table 1 vehicle and on random "
         "plausible vehicles) written as logs, read back with `quadflow identify`'s reader, noise estimated from the "
         "data, m and d given, the truth used only to score (" + _src(R, "log_path") + ")."]
    if not lp:
        return L + ["", f"Log path: {NOT_RUN}.", ""]
    L += [f"{_f(lp['n_logs'])} logs, {_f(lp['n_fits'])} fits, {_f(lp['n_converged'])} converged; target checks "
          f"{_f(lp['targets_met'])} met, {_f(lp['targets_missed'])} missed; {_f(lp['calibration_off'])} quantity "
          "sets outside the calibration band (RMS error/σ in "
          f"[{_f(R['headline'].get('setup', {}).get('calibration_band', [None])[0])}, "
          f"{_f(R['headline'].get('setup', {}).get('calibration_band', [None, None])[1])}], 95 % coverage ≥ "
          f"{_f(R['headline'].get('setup', {}).get('coverage_min_pct'))} %).", "",
          "| method | paper vehicle, noisy velocities: RMS error | RMS error/σ; 95 % coverage | random vehicles, "
          "noisy: RMS error; RMS z | smooth velocities (paper + random): RMS error; RMS z | worst state MAE, noisy / "
          "smooth | fit time, mean (wall) |", "|---|---|---|---|---|---|---|"]
    names = {"lsq": "least squares (told nothing)", "ekf": "EKF (m, d)", "pinn": "PINN (groups told nothing)"}
    for m, d in lp["methods"].items():
        pn, rn, ps, rs = (d.get(k) for k in ("paper_noisy", "random_noisy", "paper_smooth", "random_smooth"))
        if pn:
            err = ", ".join(f"{QLABEL.get(q, q)} {_f(v)} %" for q, v in pn["rms_pct"].items())
            low = ", ".join(f"{QLABEL.get(q, q)} {_f(v)} %" for q, v in pn["coverage_below_85_pct"].items())
            cal = f"{_rg(pn['rms_z'])}; {_rg(pn['coverage_pct'], '%')}" + (f" ({low})" if low else "")
            c1 = f"{err} ({_f(pn['n'])} logs)"
        else:
            c1, cal = NOT_RUN, "—"
        c3 = (f"{_rg(_rng(rn['rms_pct'].values()), '%')}; {_rg(rn['rms_z'])} ({_f(rn['n'])} logs)" if rn else NOT_RUN)
        sm = [x for x in (ps, rs) if x]
        c4 = (f"{_rg(_rng(v for x in sm for v in x['rms_pct'].values()), '%')}; "
              f"{_rg(_rng(z for x in sm for z in x['rms_z']))} ({' + '.join(_f(x['n']) for x in sm)} logs)"
              if sm else NOT_RUN)

        def st(x: dict[str, Any] | None) -> str:
            if not x or x["state_pos_mm"] is None:
                return "—"
            return f"{_f(x['state_pos_mm'])} mm, {_f(x['state_ang_mrad'])} mrad"

        c5 = f"noisy {st(pn)}; smooth {st(ps)}" if pn and pn["state_pos_mm"] is not None else "—"
        c6 = _rg(_rng(x["time_mean_s"] for x in (pn, rn, ps, rs) if x), "s")
        L.append(f"| {names.get(m, m)} | {c1} | {cal} | {c3} | {c4} | {c5} | {c6} |")
    return L + [""]


def _render_calibration(R: dict[str, Any]) -> list[str]:
    c = R["headline"].get("calibration") or {}
    L = ["Calibration counted over more distinct flights through the same harness (`benchmarks/logpath.py`; "
         + _src(R, "ekf", "lsq", "pinn") + "):", "", "| method | set | flights | RMS error/σ | 95 % coverage |",
         "|---|---|---|---|---|"]
    names = {"ekf": "EKF (m, d)", "lsq": "least squares", "pinn": "PINN (reported groups, output-error stage)"}
    for m in ("ekf", "lsq", "pinn"):
        sets = c.get(m)
        if not sets:
            L.append(f"| {names[m]} | {NOT_RUN} | — | — | — |")
            continue
        for k, v in sets.items():
            L.append(f"| {names[m]} | {k} | {_f(v['n'])} | {_rg(v['rms_z'])} | {_rg(v['coverage_pct'], '%')} |")
    return L + [""]


def _render_real(R: dict[str, Any]) -> list[str]:
    rl = R["headline"].get("real_logs")
    L = ["### Real logs", "", "Per identified segment of the shared logs: each method's status, its hover thrust "
         "against the autopilot's own figures, the σ of its torque groups and their statuses ("
         + _src(R, "real_logs") + "):",
         ""]
    if not rl or not rl.get("logs"):
        return L + [f"Real logs: {NOT_RUN}.", ""]
    ms = [m for m in ("lsq", "ekf", "pinn") if any(m in e for e in rl["logs"])]
    L += ["| log (seconds identified) | " + " | ".join(f"{m}: status; hover thrust vs the autopilot's figure; "
                                                       "torque-group σ" for m in ms) + " |",
          "|---|" + "---|" * len(ms)]
    for e in rl["logs"]:
        cells = []
        for m in ms:
            q = e.get(m)
            if not q:
                cells.append(NOT_RUN)
                continue
            hv = ", ".join(f"{k} {'+' if (v or 0) > 0 else ''}{_f(v)} %"
                           for k, v in q["hover_vs_autopilot_pct"].items())
            cells.append(f"{q['status']}; {hv or '—'}; {_rg(q['torque_sigma_pct'], '%')} "
                         f"({', '.join(q['torque_statuses'])})")
        L.append(f"| {e['log']} ({_f(e['identified_s'])} s) | " + " | ".join(cells) + " |")
    return L + [""]


def _render_rotation(R: dict[str, Any]) -> list[str]:
    h = R["headline"]
    sr, rr = h.get("sim_rotation"), h.get("real_rotation")
    tol = h.get("setup", {}).get("sim_rotation_tol_pct", {})
    L = ["### Rotational estimator (high-rate streams)", ""]
    if sr and sr.get("sets"):
        L.append(f"Simulated logs at realistic rates ({_src(R, 'sim_rotation')}): d·b/Jx, d·b/Jy within "
                 f"{_f(tol.get('groups'))} % on {_f(sr.get('roll_pitch_within'))} of {_f(sr.get('roll_pitch_fits'))} "
                 f"fits, k/Jz within {_f(sr.get('k_over_Jz_max_err_pct'))} %, motor lag and delay within "
                 f"{_f(tol.get('lag_delay'))} % on {_f(sr.get('lag_delay_within'))} of {_f(sr.get('lag_delay_fits'))}.")
    else:
        L.append(f"Simulated logs ({_src(R, 'sim_rotation')}): {NOT_RUN}.")
    L.append("")
    if not rr or not rr.get("logs"):
        return L + [f"Real logs ({_src(R, 'real_rotation')}): {NOT_RUN}.", ""]
    hz = _f(h.get("setup", {}).get("rotation_horizon_s"))
    L += [f"Real logs ({_src(R, 'real_rotation')}): rate-prediction ratio over holding the rates at {hz} s (above 1: "
          "better than holding), the best any gain reaches (fitted on the hold-out itself), the in-band correlation "
          "of the commands with the rates (feedback) and the share of the angular acceleration they explain:", "",
          f"| log, segment | status | {hz} s ratio (r, p, y) | best possible | corr(command, rate), roll/pitch | "
          "explained | torque groups identified |", "|---|---|---|---|---|---|---|"]
    for x in rr["logs"]:
        L.append(f"| {x['log']}, {x['segment']} | {x['status']} | {', '.join(_f(v) for v in x['ratio_0_1s']) or '—'} "
                 f"| {_rg(x['best_possible_0_1s'])} | {_rg(x['corr_command_rate'])} | {_rg(x['explained_pct'], '%')} "
                 f"| {_f(x['torque_identified'])} |")
    f = rr.get("fleet") or {}
    if f.get("segments"):
        L += ["", f"Fleet ({_f(f['segments'])} segments of eight flights of one vehicle): torque groups identified "
              f"{_f(f['torque_identified'])} times; b/m spreads {_f(f['b_over_m_spread_pct'])} % between segments "
              f"against a median σ of {_f(f['b_over_m_median_sigma_pct'])} %."]
    return L + [""]


def _render_speeds(R: dict[str, Any]) -> list[str]:
    h = R["headline"]
    L = ["### Speeds", ""]
    rd = h.get("read")
    if rd and rd.get("logs"):
        L.append(f"Reading the shared logs (`read_log`, best of the repeats, load {_f(rd.get('load'))}; "
                 f"{_src(R, 'read')}): " + "; ".join(f"{k} ({_f(v['size_MB'])} MB) {_f(v['best_s'])} s"
                                                       for k, v in rd["logs"].items()) + ".")
    else:
        L.append(f"Reading: {NOT_RUN}.")
    co = h.get("cosim") or {}
    if co.get("fmu_plant_default_1ms_substeps") or co.get("fmu_raw_steps_per_s"):
        L.append(f"Co-simulation ({_src(R, 'cosim', 'fmu')}): closed loop on the FMU "
                 f"{_f(co.get('fmu_plant_default_1ms_substeps'))} steps/s (1 ms substeps; "
                 f"{_f(co.get('fmu_plant_1_substep'))} with one substep per step), on the Python plant "
                 f"{_f(co.get('python_plant'))} steps/s; the FMU alone {_f(co.get('fmu_raw_steps_per_s'))} steps/s, "
                 f"built in {_f(co.get('fmu_build_s'))} s.")
    else:
        L.append(f"Co-simulation: {NOT_RUN}.")
    b = h.get("batch")
    if b and b.get("modes"):
        L.append(f"`quadflow batch` on the eight fleet flights (least squares + EKF, best wall time, load "
                 f"{_f(b.get('load'))}; {_src(R, 'batch')}): "
                 + "; ".join(f"{k} {_f(v['wall_s'])} s ({_f(v['missions_per_min'])} missions/min)"
                             for k, v in b["modes"].items())
                 + f"; 2 workers over serial {_f(b.get('speedup_pool2_over_serial'))}×.")
    else:
        L.append(f"Batch: {NOT_RUN}.")
    L.append("")
    e = h.get("end_to_end")
    if e and e.get("identify"):
        names = {"lsq": "least squares", "ekf": "EKF", "pinn": f"PINN (`--pinn {e.get('pinn') or 'default'}`)"}
        L += [f"End to end, each command in a fresh process on a {_f(h.get('setup', {}).get('end_to_end_log_s'))} s "
              f"simulated tlog ({_src(R, 'end_to_end')}): `import quadflow` {_f(e.get('import_s'))} s, `quadflow info` "
              f"{_f(e.get('info_wall_s'))} s.", "",
              "| `quadflow identify --methods` | cold numba cache: wall (fit) | warm: wall (fit) | load before |",
              "|---|---|---|---|"]
        for m, q in e["identify"].items():
            L.append(f"| {names.get(m, m)} | {_f(q['cold_wall_s'])} s ({_f(q['cold_fit_s'])} s) | "
                     f"{_f(q['warm_wall_s'])} s ({_f(q['warm_fit_s'])} s) | {_f(q['load'])} |")
    else:
        L.append(f"End to end: {NOT_RUN}.")
    return L + [""]


def render_readme_section(R: dict[str, Any]) -> str:
    """The README's results section from RESULTS.json (``R``): every figure in it comes from ``R["headline"]``."""
    h = R["headline"]
    L = [BEGIN, f"Generated by `benchmarks/run_all.py` from `benchmarks/RESULTS.json` ({R['budget']} budget, collected "
         f"{R['date'][:10]}, commit {R['git_commit'][:12]}, {R['machine']['cpus']} CPUs, shared and loaded: wall "
         "times are upper bounds, ratios measured in one run are the headline). Each part names the benchmark, the "
         "date and the budget of its result; details, versions and every benchmark's own table: "
         "[benchmarks/RESULTS.md](benchmarks/RESULTS.md).", ""]
    L += _render_log_path(R) + _render_calibration(R)
    L += ["### Side by side with the peers", "", _src(R, "filterpy", "deepxde", "output_error", "paper_config"), "",
          "| comparison | ours | peer | ours / peer |", "|---|---|---|---|"]
    for w, label in (("full", "PINN vs DeepXDE, 15 s record, equal wall time"),
                     ("3s", "PINN vs DeepXDE, 3 s window, equal wall time")):
        d = h.get(f"deepxde_{w}")
        if d:
            inv = d["error_ratio_ours_over_peer"]
            L.append(f"| {label} ({_f(d['wall_s'])} s): worst group error | {_f(d['quadflow_worst_group_pct'])} % | "
                     f"{_f(d['deepxde_worst_group_pct'])} % | {_f(inv)} |")
            invp = d["position_ratio_ours_over_peer"]
            L.append(f"| {label}: position MAE | {_f(d['quadflow_position_mm'])} mm | {_f(d['deepxde_position_mm'])} "
                     f"mm | {_f(invp)} |")
    fp = h.get("filterpy")
    if fp:
        nat = fp["filterpy_native"]["steps_per_cpu_s"]
        for k, label in (("quadflow_numba", "EKF (compiled) vs filterpy's EKF, own transitions"),
                         ("quadflow_numpy", "EKF (pure numpy) vs filterpy's EKF, own transitions")):
            if k in fp:
                L.append(f"| {label}: steps per CPU second | {_f(fp[k]['steps_per_cpu_s'])} | {_f(nat)} | "
                         f"{_f(fp[k]['ratio_over_filterpy'])} |")
    c = h.get("crb")
    if c:
        for m, label in (("oe", "output-error least squares (reference)"), ("lsq", "least squares"),
                         ("ekf", "EKF (m, d known)"), ("pinn", "PINN")):
            q = c["methods"].get(m)
            if q:
                L.append(f"| {label}: RMS group error / Cramér–Rao bound (3 s segments), {q['n']} flights | "
                         f"{_f(q['x_crb_3s_min'])}–{_f(q['x_crb_3s_max'])} × | bound | — |")
    pn = h.get("paper_network")
    if pn:
        net = h.get("setup", {}).get("paper_network", {})
        L.append(f"| the paper's network ({net.get('layers', '?')}×{net.get('hidden', '?')} tanh), current code: worst "
                 "group error, networks alone / after our "
                 f"refinement | {_f(pn['networks_alone_worst_pct'])} % / {_f(pn['worst_pct'])} % | — | — |")
    sc = h.get("scaling")
    if sc:
        L += ["", "Cost and accuracy with the record length and the log rate (paper mission looped, seed 0; worst "
              "group error, wall seconds; \"failed\": the method refused or failed on it; " + _src(R, "scaling")
              + "):", "",
              "| record | least squares | EKF | output error | PINN | bound (worst group) |",
              "|---|---|---|---|---|---|"]
        for key, row in sc.items():
            cells = []
            for m in ("lsq", "ekf", "oe", "pinn"):
                q = row.get(m)
                cells.append("skipped" if q is None else "failed" if q.get("failed") else
                             f"{_f(q['worst_pct'])} %, {_f(q['wall_s'])} s")
            crb = row.get("crb_worst_pct")
            L.append(f"| {key} | " + " | ".join(cells) + f" | {'—' if crb is None else _f(crb) + ' %'} |")
    tm = h.get("tables_mae") or h.get("paper_tables")
    if tm and tm.get("ours") and tm.get("paper"):
        st = h.get("setup", {})
        ta, tb = st.get("paper_tables", ["?", "?"])
        nz = st.get("tables_noise", {})
        L += ["", f"The paper's Tables {ta}–{tb} (MAE, paper convention) beside ours on the same mission (FMU, seed "
              f"0; {_src(R, 'paper_config' if h.get('tables_mae') else 'paper_tables')}). The paper does not state its "
              f"noise levels; ours are {_f(nz.get('position_m'))} m and "
              f"{_f(nz.get('angle_rad'))} rad, so this compares magnitudes, not like for like.", "",
              "| state | ours EKF | ours PINN | paper EKF | paper PINN |", "|---|---|---|---|---|"]
        pk = list(tm["paper"])
        for v in ("x", "y", "z", "phi", "theta", "psi"):
            ours = [_f(tm["ours"].get(m, {}).get(v)) for m in ("ekf", "pinn")]
            pap = [_f(tm["paper"][m].get(v)) for m in pk]
            L.append(f"| {v} | " + " | ".join(ours + pap) + " |")
    L += [""] + _render_real(R) + _render_rotation(R) + _render_speeds(R)
    L += [END]
    return "\n".join(L) + "\n"


def render_results_md(R: dict[str, Any]) -> str:
    L = ["# Benchmark results (generated by `python benchmarks/run_all.py`)", "",
         f"- date: {R['date']}; budget: {R['budget']}; commit: {R['git_commit']}",
         f"- machine: {R['machine']['platform']}, {R['machine']['cpus']} CPUs; {R['machine']['note']}",
         "- versions: " + ", ".join(f"{k} {v}" for k, v in R["versions"].items() if v), ""]
    if R["budget"] == "quick":
        # a benchmark whose recorded result comes from a full-budget run left out nothing
        full = {n for n, b in R["benchmarks"].items() if b.get("result_budget") == "full"}
        left = [s for s in R["skipped_in_quick"] if not any(s.startswith(LABELS.get(n, n)) for n in full)]
        L += ["Left out by the quick budget:", ""] + [f"- {s}" for s in left] + [""]
    if R["headline"].get("headline_errors"):
        L += ["Results whose JSON lacks a field the headline needs (rendered as \"not run\"): "
              + "; ".join(f"{k}: {v}" for k, v in R["headline"]["headline_errors"].items()), ""]
    L += ["| benchmark | command | exit | time [s] | result date | result budget | expected time | details |",
          "|---|---|---|---|---|---|---|---|"]
    for name, b in R["benchmarks"].items():
        md = Path(BENCHES[name].result).with_suffix(".md") if name in BENCHES else Path(f"{name}.md")
        L.append(f"| {name} | `{b.get('command', '')}` | {b.get('exit_code', '—')} | {_f(_r(b.get('elapsed_s')))} "
                 f"| {b.get('result_date') or NOT_RUN} | {b.get('result_budget') or '—'} | "
                 f"{BENCHES[name].expected if name in BENCHES else '—'} | [results/{md}](results/{md}) |")
    L += ["", "## README section (as generated)", "", render_readme_section(R).replace(BEGIN, "").replace(END, ""),
          "## Each benchmark's own report", ""]
    for name in R["benchmarks"]:
        if name not in BENCHES:
            continue
        md = RES / Path(BENCHES[name].result).with_suffix(".md")
        if md.exists():
            text = md.read_text()
            L += [text.replace("\n# ", "\n### ").replace("\n## ", "\n#### ").replace("# ", "### ", 1), ""]
    return "\n".join(L)


def result_date(name: str, r: dict[str, Any] | None) -> str | None:
    """The date of benchmark ``name``'s result: its section's (a run merged into an older file) or the file's."""
    if r is None:
        return None
    sec = BENCHES[name].section
    if sec is not None:
        part = r.get(sec)
        return part.get("date") if isinstance(part, dict) else None
    d = r.get("date") or r.get("date_utc")
    if d is None:  # the JSON records no date: the file's modification time, said so
        t = (RES / BENCHES[name].result).stat().st_mtime
        return datetime.datetime.fromtimestamp(t, datetime.UTC).isoformat(timespec="seconds") + " (file modified)"
    return str(d)


def collect(budget: str, runs: dict[str, Any], previous: dict[str, Any] | None) -> dict[str, Any]:
    res = {name: _load(name) for name in BENCHES}
    prev = (previous or {}).get("benchmarks", {})
    benches: dict[str, dict[str, Any]] = {}
    for name in BENCHES:
        r = res[name]
        date = result_date(name, r)
        p = prev.get(name) or {}
        if name in runs:
            e = dict(runs[name])
            # the budget of the result: this run's, when it succeeded (a failed run leaves the older file)
            e["result_budget"] = (r or {}).get("budget") or (budget if e.get("exit_code") == 0 else None)
        elif p.get("command") and p.get("result_date") == date and date is not None:
            e = dict(p)  # run by an earlier run_all call, and its result is still that run's
            if not e.get("result_budget") and e.get("exit_code") == 0:
                e["result_budget"] = e.get("budget") or (previous or {}).get("budget")
        else:
            e = {"command": NOT_RUN if r is None else f"not run by run_all: recorded result of {date}",
                 "result_budget": (r or {}).get("budget")}
        e["result_date"] = date
        e["result"] = None if r is None else f"benchmarks/results/{BENCHES[name].result}"
        e["result_budget"] = e.get("result_budget") or (None if r is None else "not recorded")
        benches[name] = e
    R = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "budget": budget,
         "git_commit": git_commit(), "machine": machine(), "versions": versions(), "benchmarks": benches,
         "skipped_in_quick": SKIPPED_IN_QUICK, "headline": headline({k: v for k, v in res.items() if v})}
    return R


def replace_readme_section(readme: Path, section: str) -> None:
    """Put ``section`` (markers included) in place of the text between the markers in ``readme``, atomically."""
    text = readme.read_text(encoding="utf-8")
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise SystemExit(f"run_all: error: {readme} must hold {BEGIN} once, then {END} once")
    a = text.index(BEGIN)
    b = text.index(END) + len(END)
    write_atomic(readme, text[:a] + section.rstrip("\n") + text[b:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", choices=("quick", "full"), default="quick")
    ap.add_argument("--only", default="", help=f"comma-separated subset of {list(BENCHES)}")
    ap.add_argument("--skip", default="")
    ap.add_argument("--collect-only", action="store_true", help="do not run: rebuild RESULTS.* from results/")
    ap.add_argument("--write-readme", action="store_true",
                    help="also replace README.md's text between the results markers with the rendered section")
    a = ap.parse_args(argv)
    names = [n for n in (a.only.split(",") if a.only else BENCHES) if n]
    bad = [n for n in names + a.skip.split(",") if n and n not in BENCHES]
    if bad:
        ap.error(f"unknown benchmark(s) {bad}; choose from {list(BENCHES)}")
    names = [n for n in BENCHES if n in names and n not in a.skip.split(",")]  # BENCHES' (dependency) order
    prev_p = HERE / "RESULTS.json"
    previous = json.loads(prev_p.read_text()) if prev_p.exists() else None
    t0 = time.perf_counter()
    runs: dict[str, Any] = {}
    if not a.collect_only:
        for n in names:
            runs[n] = run_bench(n, a.budget)
    R = collect(a.budget, runs, previous)
    R["elapsed_s"] = time.perf_counter() - t0
    section = render_readme_section(R)
    write_atomic(prev_p, json.dumps(R, indent=1) + "\n")
    write_atomic(HERE / "RESULTS.md", render_results_md(R))
    write_atomic(HERE / "README_results_section.md", section)
    if a.write_readme:
        replace_readme_section(HERE.parent / "README.md", section)
    failed = [n for n, r in runs.items() if r["exit_code"] != 0]
    print("wrote benchmarks/RESULTS.json, RESULTS.md, README_results_section.md"
          + (", README.md's results section" if a.write_readme else "") + f" in {R['elapsed_s']:.0f} s"
          + (f"; FAILED: {failed}" if failed else ""))
    for n, b in R["benchmarks"].items():
        print(f"  {n:14s} result {b.get('result_date') or NOT_RUN}, budget {b.get('result_budget') or '—'}")
    if R["headline"].get("headline_errors"):
        print(f"  headline: fields missing in {R['headline']['headline_errors']}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
