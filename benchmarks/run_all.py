"""Run every benchmark and regenerate the numbers the README quotes: ``benchmarks/RESULTS.json`` and ``RESULTS.md``.

Usage::

    python benchmarks/run_all.py                      # quick budget (<= 25 min on the 2-core machine)
    python benchmarks/run_all.py --budget full        # every seed and vehicle, the PINN at 240 s, 4x DeepXDE budgets
    python benchmarks/run_all.py --only filterpy,scaling   # rerun some benchmarks, keep the others' result files
    python benchmarks/run_all.py --collect-only       # rebuild RESULTS.* and the README section from results/

Each benchmark runs in its own process (``nice``), writes its own ``benchmarks/results/<name>.json`` and ``.md``;
this script then reads them all and writes ``RESULTS.json`` (machine, versions, date, git commit, budget, each
benchmark's command, time and exit code, the headline figures), ``RESULTS.md`` and
``README_results_section.md`` (the README's results section, rendered from ``RESULTS.json`` by
:func:`render_readme_section`; ``tests/test_results_readme.py`` checks that the README holds exactly it between
``<!-- results:begin -->`` and ``<!-- results:end -->``). DeepXDE and filterpy are benchmark-only dependencies:
``pip install -e ".[bench]"``.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from benchutil import git_commit, machine, write_atomic  # noqa: E402

RES = HERE / "results"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"

# name -> (script, args per budget, result file)
BENCHES: dict[str, tuple[str, dict[str, list[str]], str]] = {
    "log_path": ("bench_log_path.py", {"quick": ["--budget", "quick"], "full": ["--budget", "full"]}, "log_path.json"),
    "output_error": ("bench_output_error.py", {"quick": ["--seeds", "2", "--vehicles", "1"],
                                               "full": ["--seeds", "10", "--vehicles", "5"]}, "output_error.json"),
    "filterpy": ("bench_peer_filterpy.py", {"quick": ["--repeat", "3"], "full": ["--repeat", "5"]},
                 "peer_filterpy.json"),
    "deepxde": ("bench_peer_deepxde.py", {"quick": ["--seeds", "1", "--budget-factor", "1"],
                                          "full": ["--seeds", "3", "--budget-factor", "1,4"]}, "peer_deepxde.json"),
    "scaling": ("bench_scaling.py", {"quick": ["--pinn-max-s", "15"], "full": ["--pinn-max-s", "240"]},
                "scaling.json"),
    "paper_config": ("bench_paper_config.py", {"quick": ["--seeds", "1", "--no-default"], "full": ["--seeds", "3"]},
                     "paper_config.json"),
}
SKIPPED_IN_QUICK = [
    "log path: 2 paper seeds + 1 random vehicle (tlog) + 1 DataFlash log, noisy velocities only (full: 10 seeds, "
    "5 vehicles, four formats, noisy and smooth velocities)",
    "output error / bound: 2 paper seeds + 1 vehicle (full: 10 + 5)",
    "DeepXDE: 1 seed, equal budget only (full: 3 seeds, also 4x quadflow's wall time)",
    "scaling: the PINN on the 60 s and 240 s records at 100 Hz (it runs on 15 s and on the 10 Hz / 1 Hz logs)",
    "paper configuration: 1 seed, without the default configuration beside it (full: 3 seeds, both)",
]
LABELS = {"log_path": "log path", "output_error": "output error", "deepxde": "DeepXDE", "scaling": "scaling",
          "paper_config": "paper configuration"}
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
    script, args, _ = BENCHES[name]
    cmd = [sys.executable, str(HERE / script), *args[budget]]
    env = dict(os.environ, DDE_BACKEND="pytorch")
    print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
    t0 = time.perf_counter()
    log = RES / f"{name}.log"
    RES.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        p = subprocess.run(["nice", "-n", "5", *cmd], cwd=HERE.parent, env=env, stdout=fh, stderr=subprocess.STDOUT)
    el = time.perf_counter() - t0
    print(f"   {name}: exit {p.returncode} in {el:.0f} s (log {log.relative_to(HERE.parent)})", flush=True)
    return {"command": " ".join(["python", f"benchmarks/{script}", *args[budget]]), "exit_code": p.returncode,
            "elapsed_s": el, "log": str(log.relative_to(HERE.parent))}


# ---------------------------------------------------------------------------------------------- headline figures
def _load(name: str) -> dict[str, Any] | None:
    p = RES / BENCHES[name][2]
    return json.loads(p.read_text()) if p.exists() else None


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else float(f"{x:.{nd}g}")


def headline(res: dict[str, Any]) -> dict[str, Any]:
    """The figures the README section quotes, rounded as printed (3 significant digits)."""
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
                  "tables_noise": {"position_m": DEFAULT_NOISE["x"], "angle_rad": DEFAULT_NOISE["phi"]}}
    lpr = res.get("log_path")
    if lpr:
        h["log_path"] = {}
        for s in lpr["summary"].values():
            if s["vehicle"] == "paper" and s["velocities"] == "noisy":
                h["log_path"][s["method"]] = {"n": s["n"], "time_mean_s": _r(s["time_mean_s"])}
    return h


# ---------------------------------------------------------------------------------------------- rendering
def _f(x: Any) -> str:
    if x is None:
        return "—"
    if isinstance(x, float) and x == int(x) and abs(x) < 1e6:
        return f"{int(x)}"
    return f"{x:g}" if isinstance(x, float) else str(x)


def render_readme_section(R: dict[str, Any]) -> str:
    """The README's results section from RESULTS.json (``R``): every figure in it comes from ``R["headline"]``."""
    h = R["headline"]
    L = [BEGIN, "### Side by side with the peers (generated by `benchmarks/run_all.py`)", "",
         f"Measured in one run ({R['budget']} budget, {R['date'][:10]}, commit {R['git_commit'][:12]}, "
         f"{R['machine']['cpus']} CPUs, shared and loaded: ratios are the headline). Details, versions and every "
         "benchmark's own table: [benchmarks/RESULTS.md](benchmarks/RESULTS.md).", "",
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
              "group error, wall seconds; \"failed\": the method refused or failed on it):", "",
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
    tm = h.get("tables_mae")
    if tm:
        st = h.get("setup", {})
        ta, tb = st.get("paper_tables", ["?", "?"])
        nz = st.get("tables_noise", {})
        L += ["", f"The paper's Tables {ta}–{tb} (MAE, paper convention) beside ours on the same mission (FMU, seed "
              f"0). The paper does not state its noise levels; ours are {_f(nz.get('position_m'))} m and "
              f"{_f(nz.get('angle_rad'))} rad, so this compares magnitudes, not like for like.", "",
              "| state | ours EKF | ours PINN | paper EKF | paper PINN |", "|---|---|---|---|---|"]
        pk = list(tm["paper"])
        for v in ("x", "y", "z", "phi", "theta", "psi"):
            ours = [_f(tm["ours"].get(m, {}).get(v)) for m in ("ekf", "pinn")]
            pap = [_f(tm["paper"][m].get(v)) for m in pk]
            L.append(f"| {v} | " + " | ".join(ours + pap) + " |")
    L += ["", END]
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
    L += ["| benchmark | command | exit | time [s] | details |", "|---|---|---|---|---|"]
    for name, b in R["benchmarks"].items():
        md = Path(BENCHES[name][2]).with_suffix(".md")
        L.append(f"| {name} | `{b.get('command', '')}` | {b.get('exit_code', '—')} | {_f(_r(b.get('elapsed_s')))} "
                 f"| [results/{md}](results/{md}) |")
    L += ["", "## README section (as generated)", "", render_readme_section(R).replace(BEGIN, "").replace(END, ""),
          "## Each benchmark's own report", ""]
    for name in R["benchmarks"]:
        md = RES / Path(BENCHES[name][2]).with_suffix(".md")
        if md.exists():
            text = md.read_text()
            L += [text.replace("\n# ", "\n### ").replace("\n## ", "\n#### ").replace("# ", "### ", 1), ""]
    return "\n".join(L)


def collect(budget: str, runs: dict[str, Any], previous: dict[str, Any] | None) -> dict[str, Any]:
    res = {name: _load(name) for name in BENCHES}
    benches = dict((previous or {}).get("benchmarks", {}))
    benches.update(runs)
    for name in BENCHES:
        benches.setdefault(name, {})
        r = res[name]
        benches[name]["result_date"] = None if r is None else (r.get("date") or r.get("date_utc"))
        benches[name]["result_budget"] = None if r is None else r.get("budget")
        if name not in runs and r is not None and not benches[name].get("command"):
            # not run by this call (--skip / --only): its recorded result is used; say so, with its own budget
            benches[name]["command"] = f"not rerun: recorded result of {r.get('date', '?')}" + (
                f", budget {r['budget']}" if r.get("budget") else "")
    R = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "budget": budget,
         "git_commit": git_commit(), "machine": machine(), "versions": versions(), "benchmarks": benches,
         "skipped_in_quick": SKIPPED_IN_QUICK, "headline": headline({k: v for k, v in res.items() if v})}
    return R


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", choices=("quick", "full"), default="quick")
    ap.add_argument("--only", default="", help=f"comma-separated subset of {list(BENCHES)}")
    ap.add_argument("--skip", default="")
    ap.add_argument("--collect-only", action="store_true", help="do not run: rebuild RESULTS.* from results/")
    a = ap.parse_args(argv)
    names = [n for n in (a.only.split(",") if a.only else BENCHES) if n]
    bad = [n for n in names + a.skip.split(",") if n and n not in BENCHES]
    if bad:
        ap.error(f"unknown benchmark(s) {bad}; choose from {list(BENCHES)}")
    names = [n for n in names if n not in a.skip.split(",")]
    prev_p = HERE / "RESULTS.json"
    previous = json.loads(prev_p.read_text()) if prev_p.exists() else None
    t0 = time.perf_counter()
    runs: dict[str, Any] = {}
    if not a.collect_only:
        for n in names:  # log_path first: output_error reads its rows
            runs[n] = run_bench(n, a.budget)
    R = collect(a.budget, runs, previous)
    R["elapsed_s"] = time.perf_counter() - t0
    write_atomic(prev_p, json.dumps(R, indent=1) + "\n")
    write_atomic(HERE / "RESULTS.md", render_results_md(R))
    write_atomic(HERE / "README_results_section.md", render_readme_section(R))
    failed = [n for n, r in runs.items() if r["exit_code"] != 0]
    print(f"wrote benchmarks/RESULTS.json, RESULTS.md, README_results_section.md in {R['elapsed_s']:.0f} s"
          + (f"; FAILED: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
