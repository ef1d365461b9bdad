"""PX4 control allocation as the rotational estimator's command source (issue 10, item 2).

Simulated PX4 ULogs at realistic rates (vehicle_torque_setpoint / vehicle_thrust_setpoint 50 Hz, actuator_motors
10 Hz, sensor_combined 200 Hz; the Python plant with a first-order motor lag of 20-50 ms and an input delay of 4-6
steps, gyro noise 0.02 rad/s): the set-points through PX4's allocation (from CA_ROTOR* in half of the flights, from
the layout in the others) checked on actuator_motors, and the torque groups with the reconstruction (``commands``
auto) against the 10 Hz motors alone (``commands="motors"``). Then every real PX4 log (*.ulg) in ../shared/logs:
the check (R^2, residual, gain over nominal, whether it is used) and the prediction ratios with either command
source. The estimator never sees the truth; it is read here, after the fit, to score it. Nothing is tuned to the
real logs.

Run: ``nice -n 5 python benchmarks/bench_px4_allocation.py``; writes benchmarks/results/px4_allocation.json/.md.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchutil import git_commit, machine, write_result  # noqa: E402

from quadflow.control import Excitation  # noqa: E402
from quadflow.identify import fit  # noqa: E402
from quadflow.params import PX4_QUAD_X  # noqa: E402
from quadflow.sources.cosim import PythonPlant, fly  # noqa: E402
from quadflow.sources.logs import read_log  # noqa: E402
from quadflow.writers import write_ulog  # noqa: E402

HERE = Path(__file__).resolve().parent
LOGS = HERE.parents[1] / "shared" / "logs"
DT = 0.005
GROUPS = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz")
TOL = {"b_over_m": 0.05, "db_over_Jx": 0.05, "db_over_Jy": 0.05, "k_over_Jz": 0.10}
GYRO_NOISE = 0.02
RATES = {"actuator_motors": 10, "actuator_outputs": 10, "vehicle_torque_setpoint": 50, "vehicle_thrust_setpoint": 50,
         "vehicle_angular_velocity": 50, "vehicle_attitude": 50, "vehicle_local_position": 10, "sensor_combined": 200}
CA_4001 = {f"CA_ROTOR{i}_{k}": v for i, (x, y, km) in
           enumerate(((0.15, 0.15, 0.05), (-0.15, -0.15, 0.05), (0.15, -0.15, -0.05), (-0.15, 0.15, -0.05)))
           for k, v in (("PX", x), ("PY", y), ("KM", km))}
CHECK_KEYS = ("used", "usable", "error", "mixer_rate_hz", "motor_rate_hz", "checked_at", "saturated_excluded", "r2",
              "residual_rms", "regressor_std", "gain_over_nominal", "nominal_r2", "nominal_motor_rms",
              "thrust_sum_r2", "thrust_gain_over_nominal", "thrust_sum_used")


def _fit_row(f: Any, commands: str, truth: dict | None) -> dict:
    r = fit(f, "rotation", config={"commands": commands})
    d = r.diagnostics
    row: dict[str, Any] = {"status": str(r.status), "commands": d["command_source"], "gyro": d["gyro_source"],
                           "band_hz": d["band_hz"], "lag_s": d["lag_s"], "delay_s": d["delay_s"],
                           "prediction": {h: v["ratio"] for h, v in d["prediction"].items()
                                          if h.endswith("s") and isinstance(v, dict)},
                           "groups": {}}
    for g in GROUPS:
        e = r.groups[g]
        row["groups"][g] = {"value": e.value, "std": e.std, "status": str(e.status)}
        if truth is not None:
            rel = e.value / truth[g] - 1
            row["groups"][g].update(truth=truth[g], rel_err=rel, within_tol=abs(rel) <= TOL[g],
                                    z=(e.value - truth[g]) / e.std if e.std else math.nan)
    mc = d.get("mixer_check") or {}
    row["mixer_check"] = {k: mc.get(k) for k in CHECK_KEYS if k in mc}
    return row


def sim(tmp: Path) -> list[dict]:
    plants = [(0.02, 4), (0.035, 6), (0.05, 4), (0.03, 6)]
    rows = []
    for i, seed in enumerate((1, 2, 3, 4)):
        t0 = time.perf_counter()
        lag, steps = plants[i]
        params = CA_4001 if i % 2 else None
        fl = fly("paper", plant=PythonPlant(motor_lag=lag, delay_steps=steps), layout=PX4_QUAD_X, dt=DT,
                 duration=40.0, noise={"w1": GYRO_NOISE, "w2": GYRO_NOISE, "w3": GYRO_NOISE}, seed=seed,
                 excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=seed))
        p = tmp / f"px4_{seed}.ulg"
        write_ulog(fl, p, values="measured", message_rates=RATES, params=params)
        f = read_log(p, min_segment=5)[0]
        truth = dict(zip(GROUPS, fl.meta.true_params.groups()[:4]))  # scoring only, after the fits
        rows.append({"seed": seed, "lag": lag, "delay_steps": steps, "true_delay_s": steps * DT + DT / 2,
                     "geometry": f.meta.extra["px4_allocation"]["geometry"],
                     "auto": _fit_row(f, "auto", truth), "motors_only": _fit_row(f, "motors", truth),
                     "elapsed_s": round(time.perf_counter() - t0, 1)})
    return rows


def real() -> list[dict]:
    rows = []
    for p in sorted(LOGS.rglob("*.ulg")):
        try:
            flights = read_log(p)
        except Exception as e:  # a log the reader refuses is reported, not hidden
            rows.append({"log": p.name, "error": f"{type(e).__name__}: {e}"})
            continue
        for k, f in enumerate(flights):
            alloc = f.meta.extra.get("px4_allocation")
            row: dict[str, Any] = {"log": p.name, "segment": k + 1, "duration_s": float(f.t[-1] - f.t[0]),
                                   "mixer_stream": f.streams["mixer"].source if "mixer" in f.streams else None,
                                   "geometry": alloc["geometry"] if alloc else None}
            for cmd in ("auto", "motors"):
                try:
                    row[cmd] = _fit_row(f, cmd, None)
                except Exception as e:
                    row[cmd] = {"error": f"{type(e).__name__}: {e}"}
            rows.append(row)
    return rows


def _f(x: Any, fmt: str = ".3f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def markdown(res: dict) -> str:
    out = ["# PX4 control allocation as the command source of the rotational estimator (issue 10, item 2)", "",
           f"{res['date']}, commit {res['commit']}; {res['note']}", "",
           "## Simulated PX4 ULogs (set-points 50 Hz, actuator_motors 10 Hz, sensor_combined 200 Hz)", "",
           "| seed | geometry | R² (r, p, y) | gain/nominal | used | d·b/Jx err % | d·b/Jy err % | k/Jz err % "
           "| same, motors only (10 Hz): d·b/Jx, d·b/Jy, k/Jz err % | ratio 0.1 s (r, p, y) auto / motors |",
           "|" + "---|" * 10]
    for r in res["sim"]:
        a, m = r["auto"], r["motors_only"]
        mc = a["mixer_check"]

        def e(row: dict, g: str) -> str:
            return f"{100 * row['groups'][g]['rel_err']:+.1f}"

        out.append(f"| {r['seed']} | {r['geometry'][:28]} | {', '.join(_f(x, '.5f') for x in mc['r2'])} "
                   f"| {', '.join(_f(x, '.4f') for x in mc['gain_over_nominal'])} | {mc['used']} "
                   f"| {e(a, 'db_over_Jx')} | {e(a, 'db_over_Jy')} | {e(a, 'k_over_Jz')} "
                   f"| {e(m, 'db_over_Jx')}, {e(m, 'db_over_Jy')}, {e(m, 'k_over_Jz')} "
                   f"| {', '.join(_f(x, '.2f') for x in a['prediction']['0.1s'])} / "
                   f"{', '.join(_f(x, '.2f') for x in m['prediction']['0.1s'])} |")
    out += ["", "Summary:", "", "```"]
    for k, v in res["summary"].items():
        out.append(f"{k}: {v}")
    out += ["```", "", "## Real PX4 logs", ""]
    for r in res["real"]:
        if "error" in r:
            out.append(f"- {r['log']}: {r['error']}")
            continue
        a, m = r["auto"], r["motors"]
        mc = a.get("mixer_check") or {}
        out.append(f"- **{r['log']}** segment {r['segment']} ({r['duration_s']:.1f} s), set-points "
                   f"`{r['mixer_stream']}`, geometry {r['geometry']}")
        if mc:
            out.append(f"  - check at {mc.get('checked_at')} motor samples ({mc.get('saturated_excluded')} saturated "
                       f"left out), set-points {_f(mc.get('mixer_rate_hz'), '.1f')} Hz vs motors "
                       f"{_f(mc.get('motor_rate_hz'), '.1f')} Hz: R² (r, p, y) "
                       f"{', '.join(_f(x) for x in mc.get('r2', []))}; residual RMS "
                       f"{', '.join(_f(x, '.4f') for x in mc.get('residual_rms', []))} (regressor std "
                       f"{', '.join(_f(x, '.4f') for x in mc.get('regressor_std', []))}); gain over nominal "
                       f"{', '.join(_f(x) for x in mc.get('gain_over_nominal', []))}, thrust "
                       f"{_f(mc.get('thrust_gain_over_nominal'))}; nominal (uncalibrated) R² "
                       f"{', '.join(_f(x) for x in mc.get('nominal_r2', []))}; **used: {mc.get('used')}**")
        for name, row in (("auto", a), ("motors only", m)):
            if "error" in row:
                out.append(f"  - {name}: {row['error']}")
                continue
            gs = ", ".join(f"{g} {_f(row['groups'][g]['value'], '.3g')}±{_f(row['groups'][g]['std'], '.2g')} "
                           f"({row['groups'][g]['status']})" for g in GROUPS[1:])
            out.append(f"  - {name}: {row['commands'][:70]}; {gs}; ratio 0.1 s "
                       f"{', '.join(_f(x, '.2f') for x in row['prediction']['0.1s'])}, 0.3 s "
                       f"{', '.join(_f(x, '.2f') for x in row['prediction']['0.3s'])}")
    return "\n".join(out) + "\n"


def summary(rows: list[dict]) -> dict:
    s: dict[str, Any] = {"n": len(rows), "reconstruction_used": sum(bool(r["auto"]["mixer_check"].get("used"))
                                                                    for r in rows),
                         "min_r2": min(min(r["auto"]["mixer_check"]["r2"]) for r in rows)}
    for key in ("auto", "motors_only"):
        for g in GROUPS:
            s[f"{key}.{g}.within_tol"] = sum(r[key]["groups"][g]["within_tol"] for r in rows)
            s[f"{key}.{g}.max_abs_rel_err"] = round(max(abs(r[key]["groups"][g]["rel_err"]) for r in rows), 4)
    return s


def main() -> None:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as td:
        sim_rows = sim(Path(td))
    real_rows = real()
    res = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "commit": git_commit(), "machine": machine(),
           "note": (f"paper mission 40 s, dt {DT} s, multisine 2 % RMS 0.3-8 Hz, gyro noise {GYRO_NOISE} rad/s; "
                    f"topic rates {RATES}; wall {time.perf_counter() - t0:.0f} s on a shared machine"),
           "sim": sim_rows, "summary": summary(sim_rows), "real": real_rows}
    md = markdown(res)
    write_result(HERE / "results" / "px4_allocation.json", res, md)
    print(md)


if __name__ == "__main__":
    main()
