"""Rotational identification (quadflow.identify.rotation) on every real log in ../shared/logs (issue 10).

Writes benchmarks/results/real_rotation.json and .md: per airborne segment the torque groups with sigma and
status, lag, delay, band, the hold-out rate-prediction ratios (null RMS / model RMS) at 0.1 s and 0.3 s.
Run: ``nice -n 5 python benchmarks/bench_real_rotation.py [LOG ...]``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from quadflow.identify import fit
from quadflow.sources.logs import read_log

HERE = Path(__file__).resolve().parent
LOGS = HERE.parents[1] / "shared" / "logs"
GROUPS = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz")


def run(paths: list[Path]) -> list[dict]:
    rows = []
    for p in paths:
        t0 = time.perf_counter()
        try:
            flights = read_log(p)
        except Exception as e:  # a log the readers refuse: a row with the reason
            rows.append({"log": p.name, "error": f"{type(e).__name__}: {e}"[:300]})
            continue
        for f in flights:
            r = fit(f, "rotation")
            d = r.diagnostics
            row = {"log": p.name, "segment": f.meta.mission, "duration_s": round(f.duration, 1),
                   "status": str(r.status), "message": r.message}
            if d:
                row.update({"gyro": d.get("gyro_source"), "commands": d.get("command_source"),
                            "band_hz": d.get("band_hz"), "lag_s": d.get("lag_s"), "delay_s": d.get("delay_s"),
                            "lag_range_s": d.get("lag_range_s"), "delay_range_s": d.get("delay_range_s"),
                            "r2_in_band": {k: v["r2_in_band"] for k, v in d["axes"].items()},
                            "prediction": {h: {"ratio": v["ratio"], "ratio_roll_pitch": v["ratio_roll_pitch"]}
                                           for h, v in d["prediction"].items() if isinstance(v, dict)}})
            row["groups"] = {g: {"value": r.groups[g].value, "std": r.groups[g].std,
                                 "rel_std": (r.groups[g].std / r.groups[g].value if r.groups[g].value else None),
                                 "status": str(r.groups[g].status), "note": r.groups[g].note} for g in GROUPS}
            row["elapsed_s"] = round(time.perf_counter() - t0, 2)
            rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["# Rotational identification on real logs (quadflow.identify.rotation)", "",
           "Prediction ratio = RMS(rate held) / RMS(model) on the held-out last 25 %, raw gyro, per axis "
           "(roll, pitch, yaw); a torque group is identified only when its axis ratio at 0.1 s is >= 1.25.", "",
           "| log | seg | s | commands | band Hz | lag ms | delay ms | d·b/Jx | d·b/Jy | k/Jz | b/m | ratio 0.1 s | "
           "ratio 0.3 s |", "|" + "---|" * 13]

    def g(row: dict, k: str) -> str:
        e = row["groups"][k]
        if e["value"] is None:
            return f"— ({e['status']})"
        return f"{e['value']:.3g} ± {e['std']:.2g} ({e['status']})"

    for r in rows:
        if "error" in r:
            out.append(f"| {r['log']} | — | — | {r['error'][:120]} |" + " |" * 9)
            continue
        pr = r.get("prediction", {})
        rr = [", ".join(f"{x:.2f}" for x in pr[h]["ratio"]) if h in pr else "—" for h in ("0.1s", "0.3s")]
        out.append(f"| {r['log']} | {r['segment']} | {r['duration_s']} | {r.get('commands', '')} | "
                   f"{r['band_hz'][0]:.2g}–{r['band_hz'][1]:.3g} | {r['lag_s'] * 1e3:.0f} | {r['delay_s'] * 1e3:.0f} | "
                   f"{g(r, 'db_over_Jx')} | {g(r, 'db_over_Jy')} | {g(r, 'k_over_Jz')} | {g(r, 'b_over_m')} | "
                   f"{rr[0]} | {rr[1]} |")
    return "\n".join(out) + "\n"


def main() -> None:
    paths = [Path(a) for a in sys.argv[1:]] or sorted(p for p in LOGS.iterdir()
                                                     if p.suffix.lower() in (".bin", ".log", ".ulg", ".tlog"))
    rows = run(paths)
    res = HERE / "results"
    (res / "real_rotation.json").write_text(json.dumps(rows, indent=1, default=str))
    (res / "real_rotation.md").write_text(markdown(rows))
    print(markdown(rows))


if __name__ == "__main__":
    main()
