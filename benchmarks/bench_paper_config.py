"""The paper's own set-up re-run with the current code: its Tables 2-7 beside ours, and its PINN configuration.

- ``tables``: quadflow's FMU flies the paper mission (Table 1, 15 s at 100 Hz, noise 0.05 m / 0.01 rad, seed 0),
  identified by the EKF (m, d known, as in the paper) and the PINN (told nothing) on the whole record, paper
  convention (ISE, IAE, ITAE are sums over samples): the reconstructed states of each method against the truth,
  beside the paper's Tables 2-7 (``quadflow.metrics.PAPER_TABLES``). The paper does not state its noise levels, so
  the comparison is of magnitudes, not a like-for-like test. (``bench_paper_tables.py`` prints the same tables.)
- ``paper_network``: ``PINNConfig.paper()`` (one 4 x 80 tanh network over the record, six outputs, second-order
  residuals, physical parameters trained; our output-error refinement on top) on the log path (paper seeds
  ``--seeds``, tlog, noisy velocities, told nothing): the groups it reports, the networks' own estimate
  (``diagnostics["theta_pinn"]``, what the paper's method alone gives), state MAE, time; beside the default
  configuration on the same logs.

Writes ``benchmarks/results/paper_config.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import logpath as lp  # noqa: E402
from benchutil import machine, write_result  # noqa: E402

from quadflow.params import GROUP_NAMES  # noqa: E402

VARS = ("x", "y", "z", "phi", "theta", "psi")


def tables(seed: int) -> dict[str, Any]:
    from quadflow.metrics import INDEX_NAMES, PAPER_TABLES
    from quadflow.pipeline import fly_paper_mission_on_fmu, identify_flight

    t0 = time.perf_counter()
    flight = fly_paper_mission_on_fmu(seed=seed)
    rep = identify_flight(flight, methods=["ekf", "pinn"], convention="paper", holdout=0.0)
    out: dict[str, Any] = {"seed": seed, "indices": list(INDEX_NAMES), "ours": {}, "paper": {},
                           "status": {m: str(r.status) for m, r in rep.results.items()}}
    for m, tab in rep.indices.items():
        out["ours"][m] = {v: {c: float(tab.loc[v, c]) for c in INDEX_NAMES} for v in VARS}
    for v in VARS:
        for m, vals in PAPER_TABLES[v].items():
            out["paper"].setdefault(m, {})[v] = dict(zip(INDEX_NAMES, [float(x) for x in vals]))
    out["wall_s"] = time.perf_counter() - t0
    return out


def paper_network(seeds: int, folder: Path, default_too: bool) -> list[dict[str, Any]]:
    from quadflow.identify import fit
    from quadflow.identify.pinn import PINNConfig
    from quadflow.pipeline import load_source

    rows = []
    for s in range(seeds):
        case = lp.make_case(s, "tlog", folder, vehicle="paper", velocities="noisy")
        fl = load_source(case.path)[0]
        tg = case.truth.groups()
        for name, cfg in (("paper", PINNConfig.paper()), ("default", PINNConfig()))[: 2 if default_too else 1]:
            w = time.perf_counter()
            r = fit(fl, "pinn", config=cfg)
            wall = time.perf_counter() - w
            sc = lp.score(r, case, fl)
            tp = np.asarray(r.diagnostics.get("theta_pinn", r.theta), float)
            rows.append({"seed": s, "config": name, "status": sc.status, "wall_s": wall,
                         "rel": {g: sc.groups[g]["rel"] for g in GROUP_NAMES},
                         "rel_networks_alone": dict(zip(GROUP_NAMES, ((tp - tg) / tg).tolist())),
                         "state_mae": sc.state_mae})
            print(f"s{s} {name}: {sc.status} {wall:.0f}s worst {max(abs(v) for v in rows[-1]['rel'].values()):.3%}"
                  f" networks alone {max(abs(v) for v in rows[-1]['rel_networks_alone'].values()):.3%} "
                  f"mae {sc.state_mae}", flush=True)
        case.path.unlink(missing_ok=True)
    return rows


def _rms(v: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(v))))


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for name in sorted({r["config"] for r in rows}):
        rs = [r for r in rows if r["config"] == name]
        rel = {g: _rms([r["rel"][g] for r in rs]) for g in GROUP_NAMES}
        net = {g: _rms([r["rel_networks_alone"][g] for r in rs]) for g in GROUP_NAMES}
        out[name] = {"n": len(rs), "rms_rel": rel, "worst_rms_rel": max(rel.values()), "rms_rel_networks_alone": net,
                     "worst_rms_rel_networks_alone": max(net.values()),
                     "mae_position_m": float(np.mean([r["state_mae"].get("position_m", np.nan) for r in rs])),
                     "mae_angle_rad": float(np.mean([r["state_mae"].get("angle_rad", np.nan) for r in rs])),
                     "wall_s": float(np.mean([r["wall_s"] for r in rs])),
                     "statuses": sorted({r["status"] for r in rs})}
    return out


def markdown(o: dict[str, Any]) -> str:
    L = ["# The paper's set-up with the current code", "", f"{o['date']}, {o['machine']['note']}.", ""]
    t = o.get("tables")
    if t:
        L += [f"## Tables 2-7 (FMU, seed {t['seed']}, paper convention; statuses {t['status']})", "",
              "The paper does not state its noise levels: magnitudes, not a like-for-like test.", ""]
        for i, v in enumerate(VARS):
            L += [f"### Table {2 + i}: {v}", "", "| row | " + " | ".join(t["indices"]) + " |",
                  "|---|" + "---|" * len(t["indices"])]
            for who, src in (("ours", t["ours"]), ("paper", t["paper"])):
                for m, d in src.items():
                    L.append(f"| {who} {m} | " + " | ".join(f"{d[v][c]:.4g}" for c in t["indices"]) + " |")
            L.append("")
    s = o.get("paper_network_summary")
    if s:
        L += ["## PINNConfig.paper() on the log path (told nothing)", "",
              "| config | flights | worst group RMS error | networks alone (worst) | position MAE [mm] | "
              "angle MAE [mrad] | wall [s] | statuses |", "|---|---|---|---|---|---|---|---|"]
        for name, q in s.items():
            L.append(f"| {name} | {q['n']} | {100 * q['worst_rms_rel']:.3f} % | "
                     f"{100 * q['worst_rms_rel_networks_alone']:.2f} % | {1000 * q['mae_position_m']:.2f} | "
                     f"{1000 * q['mae_angle_rad']:.3f} | {q['wall_s']:.0f} | {', '.join(q['statuses'])} |")
        L.append("")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="paper seeds for PINNConfig.paper() (0: skip)")
    ap.add_argument("--no-tables", action="store_true")
    ap.add_argument("--no-default", action="store_true", help="skip the default configuration beside it")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "paper_config.json")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    o: dict[str, Any] = {"benchmark": "bench_paper_config", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC",
                                                                                  time.gmtime()),
                         "machine": machine()}
    if not a.no_tables:
        o["tables"] = tables(0)
    if a.seeds:
        with tempfile.TemporaryDirectory(prefix="bench-paper-") as tmp:
            rows = paper_network(a.seeds, Path(tmp), not a.no_default)
        o["paper_network_rows"] = rows
        o["paper_network_summary"] = summarise(rows)
    o["elapsed_s"] = time.perf_counter() - t0
    write_result(a.out, o, markdown(o))
    print(markdown(o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
