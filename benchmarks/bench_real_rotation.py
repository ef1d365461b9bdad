"""Rotational identification (quadflow.identify.rotation) on every real log in ../shared/logs (issue 10).

Writes benchmarks/results/real_rotation.json and .md: per airborne segment the torque groups with sigma and
status, lag, delay, band, the hold-out rate-prediction ratios (null RMS / model RMS) at 0.1 s and 0.3 s.
Run: ``nice -n 5 python benchmarks/bench_real_rotation.py [LOG ...]``.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from quadflow.identify import fit
from quadflow.identify.rotation import consistency, hover_check
from quadflow.sources.logs import read_log

HERE = Path(__file__).resolve().parent
LOGS = HERE.parents[1] / "shared" / "logs"
GROUPS = ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz")


def _iv_summary(iv: dict) -> dict:
    """2SLS per axis (value, sigma, first-stage F, partial R^2, Durbin-Wu-Hausman t) next to least squares."""
    out = {k: iv.get(k) for k in ("used", "rule", "instruments", "reason", "lag_s", "delay_s")}
    out["axes"] = {ax: {k: a.get(k) for k in ("value", "std", "first_stage_F", "partial_r2", "dwh_t", "strong",
                                              "feedback")} for ax, a in (iv.get("axes") or {}).items()}
    out["ols"] = iv.get("ols")
    return out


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
                                           for h, v in d["prediction"].items()
                                           if h.endswith("s") and isinstance(v, dict)},
                            "prediction_smoothed": {h: v["ratio"] for h, v in d["prediction"]["smoothed"].items()
                                                    if h.endswith("s") and isinstance(v, dict)},
                            "smoothed_cutoff_hz": d["prediction"]["smoothed"].get("cutoff_hz"),
                            "lag_delay_fit": d.get("lag_delay_fit"),
                            "best_possible_ratio": d.get("best_possible_ratio"), "closed_loop": d.get("closed_loop"),
                            "gyro_noise_rms": d.get("gyro_noise_rms"), "mixer_check": d.get("mixer_check"),
                            "hover": hover_check(r, f),
                            "iv": _iv_summary(d.get("iv") or {})})
            row["groups"] = {g: {"value": r.groups[g].value, "std": r.groups[g].std,
                                 "rel_std": (r.groups[g].std / r.groups[g].value if r.groups[g].value else None),
                                 "status": str(r.groups[g].status), "note": r.groups[g].note} for g in GROUPS}
            row["label"] = f"{p.name} {f.meta.mission}"
            row["elapsed_s"] = round(time.perf_counter() - t0, 2)
            rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["# Rotational identification on real logs (quadflow.identify.rotation)", "",
           "Prediction ratio = RMS(rate held) / RMS(model) on the held-out last 25 %, raw gyro, per axis "
           "(roll, pitch, yaw); smoothed: against the gyro low-passed zero-phase at the band's upper edge (the gate's "
           "target); a torque group is identified only when its axis ratio (smoothed) at 0.1 s is >= 1.25.", "",
           "| log | seg | s | commands | band Hz | lag ms | delay ms | d·b/Jx | d·b/Jy | k/Jz | b/m | ratio 0.1 s | "
           "ratio 0.3 s | ratio 0.1 s smoothed |", "|" + "---|" * 14]

    def g(row: dict, k: str) -> str:
        e = row["groups"][k]
        if e["value"] is None:
            return f"— ({e['status']})"
        return f"{e['value']:.3g} ± {e['std']:.2g} ({e['status']})"

    for r in rows:
        if "error" in r:
            out.append(f"| {r['log']} | — | — | {r['error'][:120]} |" + " |" * 10)
            continue
        if "band_hz" not in r:
            out.append(f"| {r['log']} | {r['segment']} | {r['duration_s']} | {r['status']}: {r['message'][:120]} |"
                       + " |" * 10)
            continue
        pr = r.get("prediction", {})
        rr = [", ".join(f"{x:.2f}" for x in pr[h]["ratio"]) if h in pr else "—" for h in ("0.1s", "0.3s")]
        out.append(f"| {r['log']} | {r['segment']} | {r['duration_s']} | {r.get('commands', '')} | "
                   f"{r['band_hz'][0]:.2g}–{r['band_hz'][1]:.3g} | {r['lag_s'] * 1e3:.0f} | {r['delay_s'] * 1e3:.0f} | "
                   f"{g(r, 'db_over_Jx')} | {g(r, 'db_over_Jy')} | {g(r, 'k_over_Jz')} | {g(r, 'b_over_m')} | "
                   f"{rr[0]} | {rr[1]} | "
                   + ", ".join(f"{x:.2f}" for x in r.get("prediction_smoothed", {}).get("0.1s", []))
                   + " |")
    out += ["", "Why the torque groups are withheld: best-possible 0.1 s ratio (gain and trim fitted on the hold-out "
            "itself), in-band correlation of the regressor with the rate (feedback), share of the in-band angular "
            "acceleration the model explains, gyro noise per sample; and the hover thrust g/(4 b/m) against the "
            "autopilot's figure.", "",
            "| log | seg | best ratio (r, p, y) | corr(r, w) (r, p, y) | explained % (r, p, y) | gyro noise rad/s | "
            "hover | autopilot figure | diff % |", "|" + "---|" * 9]
    for r in rows:
        if "error" in r or "best_possible_ratio" not in r:
            continue
        b, c = r["best_possible_ratio"] or {}, r["closed_loop"] or {}
        ax = ("roll", "pitch", "yaw")
        hv = r["hover"]
        ref = hv.get("compared_with")
        out.append(f"| {r['log']} | {r['segment']} | " + ", ".join(f"{b[a]['ratio']:.2f}" for a in ax if a in b)
                   + " | " + ", ".join(f"{c[a]['corr_regressor_rate']:+.2f}" for a in ax if a in c)
                   + " | " + ", ".join(f"{100 * (1 - c[a]['unexplained_share']):.0f}" for a in ax if a in c)
                   + " | " + ", ".join(f"{x:.3g}" for x in r["gyro_noise_rms"] or [])
                   + f" | {hv['hover']:.3f} | "
                   + (f"{ref} {hv['references'][ref]:.3f} | {100 * hv['rel_diff'][ref]:+.1f}"
                                                    if ref else "— | —") + " |")
    out += ["", "Closed loop: 2SLS per axis (roll, pitch, yaw): value ± sigma, first-stage F, Durbin-Wu-Hausman t; "
            "least squares beside it.", "", "| log | seg | instruments | used | 2SLS | F | t_DWH | OLS |",
            "|" + "---|" * 8]
    for r in rows:
        iv = r.get("iv")
        if not iv or not iv.get("axes"):
            continue
        ax = ("roll", "pitch", "yaw")
        a, o = iv["axes"], iv.get("ols") or {}
        out.append(f"| {r['log']} | {r['segment']} | {iv.get('instruments')} | {iv.get('used')} | "
                   + "; ".join(f"{a[x]['value']:.3g} ± {a[x]['std']:.2g}" for x in ax) + " | "
                   + ", ".join(f"{a[x]['first_stage_F']:.1f}" for x in ax) + " | "
                   + ", ".join(f"{a[x]['dwh_t']:+.1f}" for x in ax) + " | "
                   + "; ".join(f"{o[x]['value']:.3g} ± {o[x]['std']:.2g}" for x in ax if x in o) + " |")
    return "\n".join(out) + "\n"


def fleet_markdown(cons: dict) -> str:
    out = ["", "## Cross-flight consistency: fleet/ (8 ArduCopter flights, Erle PXF; not necessarily one airframe)", "",
           f"Pairs whose difference exceeds {cons['n_sigma']} combined sigma are flagged "
           "(quadflow.identify.rotation.consistency).", "",
           "| group | n | mean ± sigma (all) | spread (sd) | rel. spread | median rel sigma | chi2/dof | flagged pairs "
           "| identified n |", "|" + "---|" * 9]
    for g, info in cons["groups"].items():
        a = info.get("all", {})
        if a.get("n", 0) < 2 or "mean" not in a:
            out.append(f"| {g} | {info['n']} | — | — | — | — | — | — | {info.get('identified', {}).get('n', 0)} |")
            continue
        out.append(f"| {g} | {a['n']} | {a['mean']:.3g} ± {a['mean_std']:.2g} | {a['spread_std']:.3g} | "
                   f"{100 * a['rel_spread']:.0f} % | {100 * a['median_rel_std']:.0f} % | {a['chi2_dof']:.1f} | "
                   f"{len(a['disagree'])} | {info.get('identified', {}).get('n', 0)} |")
    return "\n".join(out) + "\n"


def main() -> None:
    paths = [Path(a) for a in sys.argv[1:]] or sorted(p for p in LOGS.iterdir()
                                                     if p.suffix.lower() in (".bin", ".log", ".ulg", ".tlog"))
    fleet = sorted((LOGS / "fleet").glob("*.[bB][iI][nN]")) if not sys.argv[1:] else []
    rows = run(paths)
    frows = run(fleet)
    cons = consistency([r for r in frows if "error" not in r])
    res = HERE / "results"
    stamp = f"{datetime.now(UTC).isoformat(timespec='seconds')}, {platform.node()} (shared 2 cores)"
    (res / "real_rotation.json").write_text(json.dumps({"date": stamp, "logs": rows, "fleet": frows,
                                                         "fleet_consistency": cons}, indent=1, default=str))
    md = f"{stamp}\n\n" + markdown(rows) + "\n## fleet/\n\n" + markdown(frows).split("\n", 2)[2] + fleet_markdown(cons)
    (res / "real_rotation.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
