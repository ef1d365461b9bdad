"""Rotational identification (quadflow.identify.rotation) on simulated flights written as logs at realistic rates.

Issue 10 targets: motors (RCOU) at 10 Hz and at 50 Hz, mixer inputs (RATE.ROut/POut/YOut) and gyro (RATE.R/P/Y)
at 50 Hz, accelerometer (IMU) at 200 Hz; the Python plant with a first-order motor lag of 20-50 ms and an input
delay of 4-6 plant steps (20-30 ms, one to two 50 Hz samples; the plant's zero-order hold adds half a step);
gyro noise 0.02 rad/s on the logged rates. Targets: d·b/Jx, d·b/Jy within 5 %, k/Jz within 10 %, lag and delay
within 20 %, sigma calibrated (RMS of z = (estimate - truth) / sigma within [0.5, 2] over the flights).
The estimator never sees the truth; the truth is read here, after the fit, to score it.

Run: ``nice -n 5 python benchmarks/bench_sim_rotation.py [--quick]``; writes benchmarks/results/sim_rotation.json/.md.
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


def cases(quick: bool) -> list[dict]:
    out = []
    plants = [(0.02, 4), (0.035, 6), (0.05, 4), (0.03, 6)]
    seeds = (1, 2) if quick else (1, 2, 3, 4)
    for i, seed in enumerate(seeds):
        lag, steps = plants[i % len(plants)]
        for rcou in (10, 50):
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
    row["elapsed_s"] = round(time.perf_counter() - t0, 1)
    return row


def summary(rows: list[dict]) -> dict:
    s: dict = {}
    for rc in sorted({r["rcou_hz"] for r in rows}):
        sel = [r for r in rows if r["rcou_hz"] == rc]
        d = {"n": len(sel),
             "lag_within_20pct": sum(abs(r["lag_err"]) <= 0.2 for r in sel),
             "delay_within_20pct": sum(abs(r["delay_err"]) <= 0.2 for r in sel),
             "min_ratio_0.1s_roll_pitch": float(min(min(r["prediction"]["0.1s"][:2]) for r in sel)),
             "min_ratio_0.1s_smoothed": [float(min(r["prediction_smoothed"]["0.1s"][i] for r in sel))
                                         for i in range(3)],
             "rms_z_lag": float(np.sqrt(np.mean([r["lag_z"] ** 2 for r in sel]))),
             "rms_z_delay": float(np.sqrt(np.mean([r["delay_z"] ** 2 for r in sel])))}
        for g in GROUPS:
            z = np.array([r["groups"][g]["z"] for r in sel])
            d[g] = {"within_tol": sum(r["groups"][g]["within_tol"] for r in sel),
                    "max_abs_rel_err": float(max(abs(r["groups"][g]["rel_err"]) for r in sel)),
                    "rms_z": float(np.sqrt(np.mean(z ** 2))),
                    "identified": sum(r["groups"][g]["status"] == "identified" for r in sel)}
        s[f"rcou_{rc}hz"] = d
    return s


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
    out += ["", "Summary (counts out of n; RMS z should lie in [0.5, 2]):", "", "```",
            json.dumps(res["summary"], indent=1, default=int), "```"]
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2 seeds instead of 4")
    a = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as td:
        rows = [one(c, Path(td)) for c in cases(a.quick)]
    res = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
           "machine": f"{platform.node()} ({platform.machine()}, {platform.processor() or 'cpu'}), shared 2 cores",
           "note": (f"paper mission 40 s, dt {DT} s, multisine excitation 2 % RMS 0.3-8 Hz, gyro noise "
                    f"{GYRO_NOISE} rad/s; wall {time.perf_counter() - t0:.0f} s under load"),
           "rows": rows, "summary": summary(rows)}
    (HERE / "results" / "sim_rotation.json").write_text(json.dumps(res, indent=1, default=str))
    (HERE / "results" / "sim_rotation.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
