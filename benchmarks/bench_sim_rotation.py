"""Rotational identification (quadflow.identify.rotation) on simulated flights written as logs at realistic rates.

Issue 10 targets: motors (RCOU) at 10 Hz and at 50 Hz, mixer inputs (RATE.ROut/POut/YOut) and gyro (RATE.R/P/Y)
at 50 Hz, accelerometer (IMU) at 200 Hz; the Python plant with a first-order motor lag of 20-50 ms and an input
delay of 4-6 plant steps (20-30 ms, one to two 50 Hz samples; the plant's zero-order hold adds half a step);
gyro noise 0.02 rad/s on the logged rates. Targets: d·b/Jx, d·b/Jy within 5 %, k/Jz within 10 %, lag and delay
within 20 %, sigma calibrated (RMS of z = (estimate - truth) / sigma within [0.5, 2] over the flights).
The estimator never sees the truth; the truth is read here, after the fit, to score it.

Run: ``nice -n 5 python benchmarks/bench_sim_rotation.py [--seeds N] [--rates 10,50] [--quick]``; writes
benchmarks/results/sim_rotation.json/.md (``-o`` elsewhere): per fit the groups with z, and per motor rate the
calibration over the distinct flights (RMS z, 95 % coverage, mean z, worst error) of every group, lag and delay,
for the reported result and for each of its two stages (equation error, output error: ``rows[i]["stages"]``,
``summary[rate]["equation_error" | "output_error"]``, ``summary[rate]["oe_used"]``: how often the rule chose the
output error).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from benchutil import git_commit, write_result

from quadflow._validate import json_safe
from quadflow.control import Excitation
from quadflow.identify import fit
from quadflow.params import ARDUPILOT_QUAD_X
from quadflow.sources.cosim import PythonPlant, fly
from quadflow.sources.logs import read_log
from quadflow.writers import write_dataflash

HERE = Path(__file__).resolve().parent
DT = 0.005
GROUPS = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz")
TOL = {"b_over_m": 0.05, "db_over_Jx": 0.05, "db_over_Jy": 0.05, "k_over_Jz": 0.10}
GYRO_NOISE = 0.02


PLANTS = [(0.02, 4), (0.035, 6), (0.05, 4), (0.03, 6)]
"""Motor lag [s] and delay [plant steps] of seeds 1-4 (the original set, kept so that its rows stay comparable);
seeds from 5 on draw theirs from ``numpy.random.default_rng(seed)``: lag uniform in 20-50 ms, 4-6 steps, redrawn
until lag + delay <= :data:`MAX_LAG_PLUS_DELAY` (the original set's largest; the paper controller loses the vehicle
at a 46 ms lag with 6 steps)."""
MAX_LAG_PLUS_DELAY = 0.07


def plant_of(seed: int) -> tuple[float, int]:
    if 1 <= seed <= len(PLANTS):
        return PLANTS[seed - 1]
    rng = np.random.default_rng(seed)
    while True:
        lag, steps = round(float(rng.uniform(0.02, 0.05)), 4), int(rng.integers(4, 7))
        if lag + steps * DT <= MAX_LAG_PLUS_DELAY + 1e-9:
            return lag, steps


def cases(seeds: int, rates: tuple[int, ...] = (10, 50)) -> list[dict]:
    """One distinct flight per seed (its own excitation phases, gyro noise, lag and delay), written once per motor
    rate: the fits of one seed at 10 and 50 Hz share the flight, so calibration is counted per rate."""
    out = []
    for seed in range(1, seeds + 1):
        lag, steps = plant_of(seed)
        for rcou in rates:
            out.append({"seed": seed, "lag": lag, "delay_steps": steps, "rcou_hz": rcou})
    return out


def one(c: dict, tmp: Path) -> dict:
    t0 = time.perf_counter()
    fl = fly("paper", plant=PythonPlant(motor_lag=c["lag"], delay_steps=c["delay_steps"]), layout=ARDUPILOT_QUAD_X,
             dt=DT, duration=40.0, noise={"w1": GYRO_NOISE, "w2": GYRO_NOISE, "w3": GYRO_NOISE}, seed=c["seed"],
             excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=c["seed"]))
    p = tmp / f"sim_{c['seed']}_{c['rcou_hz']}.bin"
    write_dataflash(fl, p, values="measured", message_rates={"RCOU": c["rcou_hz"], "RATE": 50, "ATT": 50,
                                                             "IMU": 200, "XKF1": 10, "POS": 10, "CTUN": 10})
    f = read_log(p, min_segment=5)[0]
    r = fit(f, "rotation", config={"gyro": "rates"})
    d = r.diagnostics
    truth = dict(zip(GROUPS, fl.meta.true_params.groups()[:4]))  # scoring only, after the fit
    eff_delay = c["delay_steps"] * DT + DT / 2
    row = {**c, "true_delay_s": eff_delay, "status": str(r.status), "message": r.message,
           "gyro": d["gyro_source"], "commands": d["command_source"], "band_hz": d["band_hz"],
           "lag_s": d["lag_s"], "delay_s": d["delay_s"], "lag_err": d["lag_s"] / c["lag"] - 1,
           "delay_err": d["delay_s"] / eff_delay - 1, "mixer_check": d.get("mixer_check"),
           "lag_std_s": d["lag_delay_fit"].get("lag_std_s"), "delay_std_s": d["lag_delay_fit"].get("delay_std_s"),
           "lag_z": (d["lag_s"] - c["lag"]) / d["lag_delay_fit"]["lag_std_s"] if d["lag_delay_fit"].get("lag_std_s")
           else math.nan,
           "delay_z": (d["delay_s"] - eff_delay) / d["lag_delay_fit"]["delay_std_s"]
           if d["lag_delay_fit"].get("delay_std_s") else math.nan,
           "prediction": {h: v["ratio"] for h, v in d["prediction"].items() if h.endswith("s") and isinstance(v, dict)},
           "prediction_smoothed": {h: v["ratio"] for h, v in d["prediction"]["smoothed"].items()
                                   if h.endswith("s") and isinstance(v, dict)},
           "groups": {}}
    for g in GROUPS:
        e = r.groups[g]
        rel = e.value / truth[g] - 1
        row["groups"][g] = {"value": e.value, "std": e.std, "truth": truth[g], "rel_err": rel,
                            "z": (e.value - truth[g]) / e.std if e.std else math.nan, "status": str(e.status),
                            "within_tol": abs(rel) <= TOL[g]}
    row["stages"] = stages(d, truth, c["lag"], eff_delay)
    row["elapsed_s"] = round(time.perf_counter() - t0, 1)
    return row


STAGE_GROUPS = {"roll": "db_over_Jx", "pitch": "db_over_Jy", "yaw": "k_over_Jz"}


def stages(d: dict, truth: dict, lag: float, delay: float) -> dict:
    """Both stages of the rotational fit scored against the truth (diagnostics["output_error"]): the
    equation-error and the output-error estimates with their sigmas, lag and delay; which one the result used."""
    oe = d.get("output_error") or {}
    out: dict = {"oe_used": bool(oe.get("used")), "rule": oe.get("rule") or oe.get("reason")}
    ee = oe.get("equation_error")
    if ee is None:
        return out
    est = oe.get("estimate")
    for key, s in (("ee", ee), ("oe", est)):
        if s is None:
            continue
        r: dict = {"prediction_score": s.get("prediction_score"), "converged": s.get("converged", True)}
        for ax, g in STAGE_GROUPS.items():
            v, sd = s["axes"][ax]["value"], s["axes"][ax]["std"]
            r[g] = {"value": v, "std": sd, "rel_err": v / truth[g] - 1,
                    "z": (v - truth[g]) / sd if sd else math.nan}
        for q, true in (("lag", lag), ("delay", delay)):
            v, sd = s[f"{q}_s"], s.get(f"{q}_std_s")
            r[q] = {"value": v, "std": sd, "rel_err": v / true - 1,
                    "z": (v - true) / sd if sd else math.nan}
        out[key] = r
    return out


Z95 = 1.959964


def calib(z: list[float], err: list[float] | None = None) -> dict:
    """RMS z, 95 % coverage (|z| <= 1.96), mean z (with its standard error) over the finite z; worst |error|."""
    a = np.array([v for v in z if v is not None and math.isfinite(v)])
    d: dict = {"n_z": int(a.size)}
    if a.size:
        d.update({"rms_z": float(np.sqrt(np.mean(a ** 2))), "coverage95": float(np.mean(np.abs(a) <= Z95)),
                  "mean_z": float(a.mean()), "mean_z_se": float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1
                  else math.nan, "max_abs_z": float(np.abs(a).max())})
        d["calibrated"] = bool(0.5 <= d["rms_z"] <= 2.0 and d["coverage95"] >= 0.85)
    if err is not None:
        d["max_abs_rel_err"] = float(max(abs(e) for e in err))
        d["rms_rel_err"] = float(np.sqrt(np.mean(np.square(err))))
    return d


def summary(rows: list[dict]) -> dict:
    s: dict = {}
    for rc in sorted({r["rcou_hz"] for r in rows}):
        sel = [r for r in rows if r["rcou_hz"] == rc]
        d = {"n": len(sel), "flights": len({r["seed"] for r in sel}),
             "lag_within_20pct": sum(abs(r["lag_err"]) <= 0.2 for r in sel),
             "delay_within_20pct": sum(abs(r["delay_err"]) <= 0.2 for r in sel),
             "min_ratio_0.1s_roll_pitch": float(min(min(r["prediction"]["0.1s"][:2]) for r in sel)),
             "min_ratio_0.1s_smoothed": [float(min(r["prediction_smoothed"]["0.1s"][i] for r in sel))
                                         for i in range(3)],
             "rms_z_lag": float(np.sqrt(np.mean([r["lag_z"] ** 2 for r in sel]))),
             "rms_z_delay": float(np.sqrt(np.mean([r["delay_z"] ** 2 for r in sel]))),
             "lag": calib([r["lag_z"] for r in sel], [r["lag_err"] for r in sel]),
             "delay": calib([r["delay_z"] for r in sel], [r["delay_err"] for r in sel])}
        for g in GROUPS:
            z = [r["groups"][g]["z"] for r in sel]
            d[g] = {"within_tol": sum(bool(r["groups"][g]["within_tol"]) for r in sel),
                    **calib(z, [r["groups"][g]["rel_err"] for r in sel]),
                    "identified": sum(r["groups"][g]["status"] == "identified" for r in sel)}
        d["oe_used"] = sum(bool(r.get("stages", {}).get("oe_used")) for r in sel)
        for key, name in (("ee", "equation_error"), ("oe", "output_error")):
            st = [r["stages"][key] for r in sel if key in r.get("stages", {})]
            if st:
                d[name] = {"n": len(st), "converged": sum(bool(x["converged"]) for x in st), **{
                    q: {"within_tol": sum(abs(x[q]["rel_err"]) <= TOL.get(q, 0.2) for x in st),
                        **calib([x[q]["z"] for x in st], [x[q]["rel_err"] for x in st])}
                    for q in ("lag", "delay", *STAGE_GROUPS.values())}}
        s[f"rcou_{rc}hz"] = d
    return s


def calibration_table(summ: dict) -> list[str]:
    out = ["| RCOU | quantity | fits (flights) | within tol | worst abs err % | RMS err % | RMS z | coverage 95 % "
           "| mean z (se) | max abs z | calibrated |", "|" + "---|" * 11]
    for key, d in summ.items():
        for q in ("lag", "delay", *GROUPS):
            c = d[q]
            tol = d.get(f"{q}_within_20pct") if q in ("lag", "delay") else c["within_tol"]
            out.append(f"| {key[5:]} | {q} | {d['n']} ({d['flights']}) | {tol} | {100 * c['max_abs_rel_err']:.1f} "
                       f"| {100 * c['rms_rel_err']:.1f} | {c['rms_z']:.2f} | {100 * c['coverage95']:.0f} "
                       f"| {c['mean_z']:+.2f} ({c['mean_z_se']:.2f}) | {c['max_abs_z']:.1f} "
                       f"| {'yes' if c['calibrated'] else 'NO'} |")
    return out


def stage_table(summ: dict) -> list[str]:
    """Both stages side by side (equation error / output error) per motor rate."""
    out = ["| RCOU | quantity | stage | fits | within tol | worst abs err % | RMS err % | RMS z | coverage 95 % "
           "| mean z (se) | calibrated |", "|" + "---|" * 11]
    for key, d in summ.items():
        for q in ("lag", "delay", *STAGE_GROUPS.values()):
            for name in ("equation_error", "output_error"):
                if name not in d:
                    continue
                c = d[name][q]
                z = (f"{c['rms_z']:.2f} | {100 * c['coverage95']:.0f} | {c['mean_z']:+.2f} ({c['mean_z_se']:.2f}) | "
                     f"{'yes' if c['calibrated'] else 'NO'}") if c.get("n_z") else "— | — | — | —"
                out.append(f"| {key[5:]} | {q} | {name.replace('_', ' ')} | {d[name]['n']} | {c['within_tol']} "
                           f"| {100 * c['max_abs_rel_err']:.1f} | {100 * c['rms_rel_err']:.1f} | {z} |")
    return out


def markdown(res: dict) -> str:
    out = ["# Rotational identification on simulated logs at realistic rates (issue 10)", "",
           f"{res['date']}, {res['machine']}; {res['note']}", "",
           "| seed | RCOU Hz | commands used | lag ms (true) | delay ms (true) | d·b/Jx err % (z) | d·b/Jy err % (z) "
           "| k/Jz err % (z) | b/m err % (z) | ratio 0.1 s raw (r, p, y) | ratio 0.1 s smoothed |", "|" + "---|" * 11]
    def g(r: dict, k: str) -> str:
        e = r["groups"][k]
        return f"{100 * e['rel_err']:+.1f} ({e['z']:+.1f})"

    for r in res["rows"]:
        out.append(f"| {r['seed']} | {r['rcou_hz']} | {r['commands'][:60]} | {1e3 * r['lag_s']:.1f}±"
                   f"{1e3 * (r['lag_std_s'] or math.nan):.1f} ({1e3 * r['lag']:.0f}) "
                   f"| {1e3 * r['delay_s']:.1f}±{1e3 * (r['delay_std_s'] or math.nan):.1f} "
                   f"({1e3 * r['true_delay_s']:.1f}) "
                   f"| {g(r, 'db_over_Jx')} | {g(r, 'db_over_Jy')} | {g(r, 'k_over_Jz')} | {g(r, 'b_over_m')} | "
                   + ", ".join(f"{x:.1f}" for x in r["prediction"]["0.1s"]) + " | "
                   + ", ".join(f"{x:.1f}" for x in r["prediction_smoothed"]["0.1s"]) + " |")
    out += ["", "Calibration per motor rate (z = (estimate - truth) / sigma over the distinct flights; calibrated: "
            "RMS z in [0.5, 2] and 95 % coverage >= 85 %; tolerances 5 % d·b/Jx, d·b/Jy, b/m, 10 % k/Jz, 20 % lag and "
            "delay):", "", *calibration_table(res["summary"]), "",
            "Both stages (diagnostics[\"output_error\"]; the table above is what the result reports, output error "
            "where the rule chose it: " + ", ".join(f"{k[5:]} {d['oe_used']} of {d['n']}" for k, d in
                                                   res["summary"].items()) + "):", "", *stage_table(res["summary"]), "",
            "Summary (counts out of n; RMS z should lie in [0.5, 2]):", "", "```",
            json.dumps(json_safe(res["summary"]), indent=1), "```"]
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2 seeds (shorthand for --seeds 2)")
    ap.add_argument("--seeds", type=int, default=4, help="distinct flights, seeds 1..N (default 4)")
    ap.add_argument("--rates", default="10,50", help="motor (RCOU) rates [Hz], comma-separated (default 10,50)")
    ap.add_argument("-o", "--out", type=Path, default=HERE / "results" / "sim_rotation.json",
                    help="result JSON (the .md beside it)")
    a = ap.parse_args()
    n = 2 if a.quick else a.seeds
    if n < 1:
        ap.error(f"--seeds must be at least 1, got {n}")
    try:
        rates = tuple(int(v) for v in a.rates.split(","))
    except ValueError:
        ap.error(f"--rates must be comma-separated integers [Hz], got {a.rates!r}")
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for c in cases(n, rates):
            rows.append(one(c, Path(td)))
            print(f"seed {c['seed']} RCOU {c['rcou_hz']} Hz: " + ", ".join(
                f"{g} {100 * v['rel_err']:+.1f} % (z {v['z']:+.1f})" for g, v in rows[-1]["groups"].items()),
                flush=True)
    res = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
           "machine": f"{platform.node()} ({platform.machine()}, {platform.processor() or 'cpu'}), shared 2 cores",
           "commit": git_commit(),
           "note": (f"paper mission 40 s, dt {DT} s, multisine excitation 2 % RMS 0.3-8 Hz, gyro noise "
                    f"{GYRO_NOISE} rad/s; {n} distinct flights x motor rates {', '.join(map(str, rates))} Hz; wall "
                    f"{time.perf_counter() - t0:.0f} s under load"),
           "rows": rows, "summary": summary(rows)}
    write_result(a.out, res, markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
