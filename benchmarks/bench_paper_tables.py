"""The paper's Tables 2-7 for our run, beside the paper's own numbers (paper convention: sums over samples).

Scenario: the README's main job — quadflow's FMU flies the paper mission (Table 1, 15 s at 100 Hz, noise
0.05 m / 0.01 rad, seed 0), identified by the EKF (m, d known, as in the paper) and the PINN (told nothing) on the
whole record (no hold-out, as in the paper). Rows: the reconstructed states of each method against the truth.

Run: ``python benchmarks/bench_paper_tables.py [--seed 0] [--out benchmarks/results/paper_tables.md]``; the same
numbers go to ``--json`` (default: ``--out`` with ``.json``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.metrics import INDEX_NAMES, PAPER_TABLES  # noqa: E402
from quadflow.pipeline import fly_paper_mission_on_fmu, identify_flight  # noqa: E402

UNITS = {"x": "m", "y": "m", "z": "m", "phi": "rad", "theta": "rad", "psi": "rad"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "paper_tables.md"))
    ap.add_argument("--json", default=None, help="the same numbers as JSON (default: --out with .json)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    flight = fly_paper_mission_on_fmu(seed=args.seed)
    rep = identify_flight(flight, methods=["ekf", "pinn"], convention="paper", holdout=0.0)
    lines = [f"# The paper's Tables 2-7, reproduced (seed {args.seed}; {time.perf_counter() - t0:.0f} s)", "",
             "Paper convention (ISE, IAE, ITAE are sums over the 1500 samples, ITAE = sum t_k |e_k|). 'ours' rows: "
             "reconstructed states (EKF filter estimate, PINN network output) vs the FMU's true states; "
             "'paper' rows: the paper's Tables 2-7.", ""]
    for i, var in enumerate(("x", "y", "z", "phi", "theta", "psi")):
        lines += [f"## Table {2 + i}: {var} [{UNITS[var]}]", "", "| row | " + " | ".join(INDEX_NAMES) + " |",
                  "|---|" + "---|" * len(INDEX_NAMES)]
        for method, tab in rep.indices.items():
            lines.append(f"| ours {method.upper()} | " + " | ".join(f"{tab.loc[var, c]:.4g}" for c in INDEX_NAMES)
                         + " |")
        for method, vals in PAPER_TABLES[var].items():
            lines.append(f"| paper {method} | " + " | ".join(f"{v:.4g}" for v in vals) + " |")
        lines.append("")
    for method, r in rep.results.items():
        lines.append(f"- {method}: {r.status} in {r.elapsed_s:.1f} s")
    text = "\n".join(lines) + "\n"
    doc = {"benchmark": "paper_tables", "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
           "seed": args.seed, "convention": "paper", "wall_s": time.perf_counter() - t0,
           "ours": {m: {v: {c: float(str(tab.loc[v, c])) for c in INDEX_NAMES} for v in UNITS}
                    for m, tab in rep.indices.items()},
           "paper": {v: {m: dict(zip(INDEX_NAMES, map(float, vals), strict=True))
                         for m, vals in PAPER_TABLES[v].items()} for v in UNITS},
           "status": {m: str(r.status) for m, r in rep.results.items()},
           "fit_s": {m: r.elapsed_s for m, r in rep.results.items()}}
    atomic_write_text(args.json or str(Path(args.out).with_suffix(".json")), json.dumps(doc, indent=1) + "\n")
    atomic_write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
