"""Least-squares benchmark on the user's path: simulated flights written as logs, read back, identified blind.

Every case flies the paper mission (15 s at 100 Hz) in closed loop, writes it as a log (the format rotates with the
seed: quadflow's tlog, a tlog encoded with pymavlink directly, DataFlash .bin, ULog), reads it back with
``quadflow.pipeline.load_source`` exactly as a user's log, and fits ``lsq`` with nothing known (``known=None``; the
noise comes from the reader's estimate). The truth is used only for scoring (``benchmarks/logpath.py``).

Groups (the brief of issue 7): the Table 1 vehicle on noise seeds 0-9 and random plausible vehicles 10-19 (the
seed picks the vehicle and the noise draw), each with noisy velocity channels (white noise on every state channel)
and with smooth ones (noise-free velocities, as an autopilot's estimate). Per set and identifiable group: RMS
relative error, RMS z (error / sigma) and the coverage of the 95 % interval; and per group over all 40 flights (the
target of issue 7: RMS z in [0.5, 2], coverage >= 85 %).

Stress variants (beyond the brief, to check that sigma stays honest when the model or the noise is not what least
squares assumes), 8 flights each, paper and random vehicles alternating:

- ``drag``: the plant has linear drag 0.3 1/s on the velocities (the model has none);
- ``qdrag``: quadratic drag 0.1 |v| v [1/m] instead (least squares' nuisance term is linear);
- ``lag``: the rotors follow their commands with a 30 ms first-order lag (the model has none);
- ``coloured``: the measurement noise is AR(1) with coefficient 0.8 per sample (same marginal sigma): correlated
  errors, as a filtered estimate has.

Noise-free logs (``--states N``, default 15): the flights written with ``values="states"`` (no sensor noise: the
channels are exact up to the log's float32 / centidegree encoding, the commands rounded to whole PWM microseconds,
or float32 thrust in ULog), formats tlog / DataFlash / ULog rotating, paper and random vehicles alternating. Here
sigma can only come from the log's own resolution and least squares' numerical floor (issue 7: sigma must not be
below what the quantisation and the command rounding allow).

Run: ``python benchmarks/bench_lsq.py [--paper 10] [--random 10] [--stress 8] [--states 15] [--out ...]``;
``--lsq-file F`` scores another (single-file) implementation of least squares on the same cases (e.g. ``git show
46912d3:quadflow/identify/lsq.py > /tmp/lsq_old.py`` for the numbers before issue 7); ``--before R.json`` adds a
before/after table to the .md (``--report-only`` rewrites the .md from the JSON without running).
"""

from __future__ import annotations

import argparse
import importlib.util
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import logpath as lp  # noqa: E402

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.flight import Flight  # noqa: E402
from quadflow.params import ARDUPILOT_QUAD_X, GROUP_NAMES, PLUS_PAPER, PX4_QUAD_X, TABLE1  # noqa: E402
from quadflow.sources.cosim import PythonPlant, fly  # noqa: E402

Z95 = 1.959963984540054


class LagDragPlant(PythonPlant):
    """The model as a plant plus what it lacks: linear drag ``-cd v`` and quadratic drag ``-cq |v| v`` on the
    velocities, a first-order rotor lag ``tau`` [s] on the commands (RK4 with the commands held over each step)."""

    def __init__(self, cd: float = 0.0, tau: float = 0.0, cq: float = 0.0) -> None:
        super().__init__()
        self.cd, self.tau, self.cq = float(cd), float(tau), float(cq)
        self._u: np.ndarray | None = None

    @property
    def description(self) -> str:
        return (f"quadflow model + linear drag {self.cd} 1/s + quadratic drag {self.cq} 1/m + rotor lag "
                f"{self.tau} s (RK4)")

    def reset(self, s0: Any, params: Any, layout: Any) -> None:
        super().reset(s0, params, layout)
        self._u = None

    def step(self, u: Any, dt: float) -> list[float]:
        u = np.asarray(u, dtype=np.float64)
        if self.tau > 0:
            self._u = u.copy() if self._u is None else self._u + (1.0 - math.exp(-dt / self.tau)) * (u - self._u)
            u = self._u
        m, th, cd, cq, s = self._model, self._theta, self.cd, self.cq, self._s

        def f(x: np.ndarray) -> np.ndarray:
            d = np.array(m.f(0.0, x, u, th), dtype=np.float64)
            d[3:6] -= cd * x[3:6] + cq * np.linalg.norm(x[3:6]) * x[3:6]
            return d

        k1 = f(s)
        k2 = f(s + 0.5 * dt * k1)
        k3 = f(s + 0.5 * dt * k2)
        k4 = f(s + dt * k3)
        self._s = s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return self._s.tolist()


def _ar1(rng: np.random.Generator, n: int, sigma: float, rho: float) -> np.ndarray:
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0]
    c = math.sqrt(1.0 - rho * rho)
    for i in range(1, n):
        x[i] = rho * x[i - 1] + c * e[i]
    return sigma * x


def stress_case(seed: int, fmt: str, folder: Path, variant: str, vehicle: str) -> lp.Case:
    """One stress flight (``drag``, ``lag`` or ``coloured``) written as a log of format ``fmt``."""
    params = TABLE1 if vehicle == "paper" else lp.random_vehicle(np.random.default_rng(1000 + seed))
    layout = PX4_QUAD_X if fmt == "ulg" else ARDUPILOT_QUAD_X if fmt == "tlog-pymavlink" else (
        PLUS_PAPER if vehicle == "paper" else ARDUPILOT_QUAD_X)
    plant = {"drag": LagDragPlant(cd=0.3), "qdrag": LagDragPlant(cq=0.1), "lag": LagDragPlant(tau=0.03)}.get(variant)
    f = fly("paper", params=params, layout=layout, noise=lp.NOISY, seed=seed, plant=plant)
    if variant == "coloured":
        rng = np.random.default_rng(5000 + seed)
        meas = f.measurements
        for c in meas.columns:
            meas[c] = f.states[c].to_numpy() + _ar1(rng, f.n, lp.NOISY[c], 0.8)
        f = Flight(f.t, f.inputs, f.states, meas, f.meta)
    return lp.write_case(f, params, fmt, folder, f"{variant}-{vehicle}-s{seed}-{fmt.replace('-', '_')}", "noisy")


STATES_FORMATS = ("tlog", "bin", "ulg")


def states_case(i: int, folder: Path) -> lp.Case:
    """Noise-free log ``i``: flight i (paper vehicle seed i for even i, random vehicle 10 + i for odd i) written
    with ``values="states"`` as format ``STATES_FORMATS[i % 3]``."""
    from quadflow import writers

    vehicle = "paper" if i % 2 == 0 else "random"
    seed = i if vehicle == "paper" else 10 + i
    fmt = STATES_FORMATS[i % len(STATES_FORMATS)]
    f, params = lp.fly_case(seed, vehicle=vehicle, layout=PX4_QUAD_X if fmt == "ulg" else None)
    remap = f.meta.layout.name == PLUS_PAPER.name
    name = folder / f"states-{vehicle}-s{seed}"
    if fmt == "tlog":
        path = writers.write_tlog(f, name.with_suffix(".tlog"), values="states", remap_motors=remap,
                                  boot_time_s=lp.BOOT_S)
    elif fmt == "bin":
        path = writers.write_dataflash(f, name.with_suffix(".bin"), values="states", remap_motors=remap,
                                       boot_time_s=lp.BOOT_S)
    else:
        path = writers.write_ulog(f, name.with_suffix(".ulg"), values="states", boot_time_s=lp.BOOT_S)
    return lp.Case(name=name.name + f"-{fmt}", path=Path(path), truth=params, truth_flight=f, fmt=fmt,
                   velocities="states", saturation=0.0)


def _load_lsq(path: Path | None) -> Any:
    if path is None:
        from quadflow.identify import lsq

        return lsq
    spec = importlib.util.spec_from_file_location("quadflow.identify._lsq_alt", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def run_one(case: lp.Case, lsq: Any) -> dict[str, Any]:
    from quadflow.pipeline import load_source

    flights = load_source(case.path)
    fl = flights[0]
    t0 = time.perf_counter()
    r = lsq.fit(fl)
    elapsed = time.perf_counter() - t0
    sc = lp.score(r, case, fl)
    return {"case": case.name, "fmt": case.fmt, "status": str(getattr(r.status, "value", r.status)),
            "message": r.message, "fit_s": elapsed, "saturation": case.saturation,
            "groups": {g: {k: sc.groups[g][k] for k in ("value", "std", "truth", "rel", "z")} for g in GROUP_NAMES},
            "drag": (r.diagnostics.get("drag") or {}).get("value"),
            "noise_method": dict(fl.meta.noise_method) if hasattr(fl.meta, "noise_method") else {}}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"n": len(rows), "statuses": sorted({r["status"] for r in rows})}
    for g in GROUP_NAMES:
        rel = [r["groups"][g]["rel"] for r in rows if r["groups"][g]["rel"] is not None]
        z = [r["groups"][g]["z"] for r in rows if r["groups"][g]["z"] is not None]
        sd = [r["groups"][g]["std"] / r["groups"][g]["truth"] for r in rows if r["groups"][g]["std"]]
        out[g] = {"rms_rel_error_pct": 100 * lp.rms(rel), "max_abs_rel_error_pct": 100 * max(map(abs, rel)),
                  "mean_rel_std_pct": 100 * float(np.mean(sd)) if sd else None, "rms_z": lp.rms(z),
                  "max_abs_z": max(map(abs, z)) if z else None,
                  "coverage_95": float(np.mean([abs(x) <= Z95 for x in z])) if z else None, "n": len(z)}
    return out


def _compare_md(doc: dict[str, Any], before: dict[str, Any]) -> list[str]:
    """Before/after rows (RMS z, coverage, RMS error) per group: all the brief's flights and each stress set."""
    lines = ["", f"## Before and after on the same cases (before: {before['implementation']})", "",
             "| set | group | RMS z before -> after | 95 % coverage before -> after | RMS error % before -> after |",
             "|---|---|---|---|---|"]
    sets = [("all (brief)", "summary")] + [(k, "summary_stress") for k in doc["summary_stress"]]
    for name, part in sets:
        a, b = doc[part].get(name), before.get(part, {}).get(name)
        if a is None or b is None:
            continue
        for g in GROUP_NAMES:
            lines.append(f"| {name} | {g} | {b[g]['rms_z']:.2f} -> {a[g]['rms_z']:.2f} | "
                         f"{100 * b[g]['coverage_95']:.0f} -> {100 * a[g]['coverage_95']:.0f} % | "
                         f"{b[g]['rms_rel_error_pct']:.3f} -> {a[g]['rms_rel_error_pct']:.3f} |")
    return lines


def _md(doc: dict[str, Any], before: dict[str, Any] | None = None) -> str:
    lines = [f"# Least squares on the log path ({doc['implementation']})", "",
             f"{doc.get('date', '')}, {doc['machine'].get('platform', '')}; flights: {doc.get('flights', 'same')}", "",
             doc["scenario"], "", "Targets (issue 7, item 3): RMS z per group in [0.5, 2] and 95 % coverage >= 85 %.",
             "", "| set | n | group | RMS error % | mean sigma % | RMS z | max abs z | 95 % coverage |",
             "|---|---|---|---|---|---|---|---|"]
    for name, s in list(doc["summary"].items()) + list(doc["summary_stress"].items()):
        for g in GROUP_NAMES:
            e = s[g]
            lines.append(f"| {name} | {e['n']} | {g} | {e['rms_rel_error_pct']:.3g} | "
                         f"{(e['mean_rel_std_pct'] or float('nan')):.3g} | {e['rms_z']:.2f} | "
                         f"{(e['max_abs_z'] or float('nan')):.2f} | {100 * (e['coverage_95'] or 0):.0f} % |")
    lines += ["", f"Pooled over the brief's groups: RMS z {doc['pooled']['rms_z']:.2f}, coverage "
              f"{100 * doc['pooled']['coverage_95']:.0f} % ({doc['pooled']['n']} group estimates). Targets per "
              f"group over all the brief's flights: {'met' if doc['targets_met'] else 'NOT met'}; in every set "
              f"separately: {'met' if doc['targets_met_in_every_set'] else 'not met'} (with 10 flights one "
              "miss is 90 %, two 80 %: at 95 % true coverage two or more misses happen in 9 % of sets).", "",
              f"Fit time (median over cases, log already read): {doc['time_per_fit_s']['median']:.2f} s "
              f"(max {doc['time_per_fit_s']['max']:.2f} s) on {doc['machine']['cpu_count']} shared cores.", ""]
    if before is not None:
        lines += _compare_md(doc, before)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paper", type=int, default=10, help="paper-vehicle noise seeds 0..N-1")
    ap.add_argument("--random", type=int, default=10, help="number of random vehicles")
    ap.add_argument("--random-seed0", type=int, default=10,
                    help="first random-vehicle seed (default 10: noise draws independent of the paper seeds 0-9)")
    ap.add_argument("--stress", type=int, default=8, help="flights per stress variant (0: none)")
    ap.add_argument("--states", type=int, default=15, help="noise-free logs (values='states'; 0: none)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "lsq.json")
    ap.add_argument("--lsq-file", type=Path, default=None,
                    help="score this single-file lsq.py (e.g. from git history) instead of quadflow's package")
    ap.add_argument("--before", type=Path, default=None,
                    help="results JSON of an earlier run (e.g. with --lsq-file): a before/after table in the .md")
    ap.add_argument("--report-only", action="store_true", help="rewrite the .md from --out's JSON, run nothing")
    args = ap.parse_args(argv)
    before = json.loads(args.before.read_text()) if args.before else None
    if args.report_only:
        doc = json.loads(args.out.read_text())
        atomic_write_text(args.out.with_suffix(".md"), _md(doc, before))
        return 0
    lsq = _load_lsq(args.lsq_file)
    load0 = os.getloadavg()
    rows: dict[str, list[dict[str, Any]]] = {}
    stress: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_lsq_") as tmp:
        folder = Path(tmp)
        for vel in ("noisy", "smooth"):
            for vehicle, seeds in (("paper", range(args.paper)),
                                   ("random", range(args.random_seed0, args.random_seed0 + args.random))):
                key = f"{vehicle}/{vel}"
                for seed in seeds:
                    fmt = lp.FORMATS[seed % len(lp.FORMATS)]
                    case = lp.make_case(seed, fmt, folder, vehicle=vehicle, velocities=vel)
                    row = run_one(case, lsq)
                    rows.setdefault(key, []).append(row)
                    print(f"{key:13s} s{seed} {fmt:15s} {row['status']:13s} " + " ".join(
                        f"{100 * d['rel']:+.3f}%/{d['z']:+.1f}" if d["z"] is not None else "--"
                        for d in row["groups"].values()), flush=True)
        for variant in ("drag", "qdrag", "lag", "coloured") if args.stress else ():
            for seed in range(args.stress):
                fmt = lp.FORMATS[seed % len(lp.FORMATS)]
                vehicle = "paper" if seed % 2 == 0 else "random"
                case = stress_case(seed, fmt, folder, variant, vehicle)
                row = run_one(case, lsq)
                stress.setdefault(variant, []).append(row)
                print(f"{variant:13s} s{seed} {fmt:15s} {row['status']:13s} " + " ".join(
                    f"{100 * d['rel']:+.3f}%/{d['z']:+.1f}" if d["z"] is not None else "--"
                    for d in row["groups"].values()), flush=True)
        for i in range(args.states):
            case = states_case(i, folder)
            row = run_one(case, lsq)
            stress.setdefault(f"states/{case.fmt}", []).append(row)
            print(f"states        {case.name:28s} {row['status']:13s} " + " ".join(
                f"{100 * d['rel']:+.5f}%/{d['z']:+.1f}" if d["z"] is not None else "--"
                for d in row["groups"].values()), flush=True)
    summary = {k: summarise(v) for k, v in rows.items()}
    summary_stress = {k: summarise(v) for k, v in stress.items()}
    states_rows = [r for k, v in stress.items() if k.startswith("states/") for r in v]
    if states_rows:
        summary_stress["states (all)"] = summarise(states_rows)
    allz = [r["groups"][g]["z"] for v in rows.values() for r in v for g in GROUP_NAMES
            if r["groups"][g]["z"] is not None]
    pooled = {"rms_z": lp.rms(allz), "coverage_95": float(np.mean([abs(z) <= Z95 for z in allz])), "n": len(allz)}
    per_group = summarise([r for v in rows.values() for r in v])  # each group over all the brief's flights
    met = all(0.5 <= per_group[g]["rms_z"] <= 2.0 and per_group[g]["coverage_95"] >= 0.85 for g in GROUP_NAMES)
    met_sets = all(0.5 <= s[g]["rms_z"] <= 2.0 and s[g]["coverage_95"] >= 0.85
                   for s in summary.values() for g in GROUP_NAMES)
    times = [r["fit_s"] for v in list(rows.values()) + list(stress.values()) for r in v]
    doc = {
        "benchmark": "lsq (log path)",
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "flights": "distinct (benchmarks/logpath.py: a 0.3 % multisine dither per seed)",
        "implementation": str(args.lsq_file) if args.lsq_file else "quadflow/identify/lsq/",
        "scenario": ("paper mission 15 s @ 100 Hz flown in closed loop, written as tlog / pymavlink tlog / DataFlash / "
                     "ULog (rotating with the seed), read with load_source, lsq.fit(known=None); noise from the "
                     f"reader; paper vehicle seeds 0-{args.paper - 1}, random vehicles {args.random_seed0}-"
                     f"{args.random_seed0 + args.random - 1}; noisy: white noise 0.05 m, 0.05 m/s, "
                     "0.01 rad, 0.01 rad/s on every channel; smooth: velocities noise-free"),
        "summary": {"all (brief)": per_group, **summary}, "summary_stress": summary_stress, "pooled": pooled,
        "targets_met": bool(met), "targets_met_in_every_set": bool(met_sets),
        "time_per_fit_s": {"median": float(np.median(times)), "max": float(np.max(times))},
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "loadavg_start": list(load0),
                    "loadavg_end": list(os.getloadavg()),
                    "note": "shared 2-core machine with other engineers' jobs running: timings are pessimistic"},
        "cases": rows, "stress_cases": stress,
    }
    atomic_write_text(args.out, json.dumps(doc, indent=2, default=float))
    atomic_write_text(args.out.with_suffix(".md"), _md(doc, before))
    print(_md(doc, before))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
