"""End-to-end times as a user sees them: ``quadflow identify`` of a 15 s simulated tlog in a fresh process.

The log: the paper mission (Table 1 vehicle, 15 s at 100 Hz, noise seed 0, every state channel noisy) written with
quadflow's own tlog writer (``benchmarks/logpath.py``, as the log-path benchmark writes it). Then, each command in
its own fresh ``python -m quadflow`` process, timed by wall clock from here (start-up, imports, reading, the
least-squares start, the fit, the report files and figures: the default command, nothing turned off):

- ``import quadflow`` alone (in-process import time and the process's wall time), ``--repeat`` times;
- ``quadflow info LOG``;
- ``quadflow identify LOG --methods M`` for M in lsq, ekf, pinn (the PINN in its default configuration, ``--pinn
  default``): first with a cold numba cache (``NUMBA_CACHE_DIR`` a fresh empty folder, so numba compiles the
  kernels and writes them there), then ``--repeat`` warm runs on that same folder (numba loads them).

Per run: wall seconds, exit code, the load average just before it (``os.getloadavg``: the development machine is
shared, so wall times are upper bounds), and the times quadflow itself records in ``report.json`` (the method's fit
``results[M].elapsed_s`` and the mission's ``meta.elapsed_s``). Writes ``benchmarks/results/end_to_end.json`` and
``.md`` (atomically, via benchutil).

Usage: ``python benchmarks/bench_end_to_end.py [--methods lsq,ekf,pinn] [--repeat 1] [--pinn default]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import logpath  # noqa: E402
from benchutil import git_commit, machine, write_result  # noqa: E402

IMPORT_CODE = "import time; t = time.perf_counter(); import quadflow; print('IMPORT', time.perf_counter() - t)"


def _env(cache: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "QUADFLOW_CACHE_DIR")}
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = cache
    env.setdefault("MPLBACKEND", "Agg")
    return env


def _run(cmd: list[str], env: dict[str, str], timeout: float) -> dict[str, Any]:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as e:
        rc, out, err = 124, str(e.stdout or ""), f"timed out after {timeout:.0f} s"
    wall = time.perf_counter() - t0
    row: dict[str, Any] = {"wall_s": wall, "exit_code": rc, "load_1min_before": load}
    if rc != 0:
        row["error"] = (err or out)[-1500:]
    row["_stdout"] = out
    return row


def _report_times(out_dir: Path, method: str) -> dict[str, Any]:
    p = out_dir / "report.json"
    if not p.exists():
        hits = sorted(out_dir.rglob("report.json"))
        if not hits:
            return {}
        p = hits[0]
    doc = json.loads(p.read_text(encoding="utf-8"))
    res = (doc.get("results") or {}).get(method) or {}
    return {"fit_s": res.get("elapsed_s"), "status": res.get("status"),
            "mission_s": (doc.get("meta") or {}).get("elapsed_s")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", default="lsq,ekf,pinn")
    ap.add_argument("--pinn", choices=("default", "fast", "paper"), default="default")
    ap.add_argument("--repeat", type=int, default=1, help="warm runs per method (and import / info runs)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per command")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "end_to_end.json")
    a = ap.parse_args(argv)
    methods = [m for m in a.methods.split(",") if m]
    bad = [m for m in methods if m not in ("lsq", "ekf", "pinn")]
    if bad or a.repeat < 1:
        ap.error(f"--methods: choose from lsq, ekf, pinn (got {bad}); --repeat >= 1")
    py = sys.executable
    t_all = time.perf_counter()
    out: dict[str, Any] = {
        "benchmark": "end to end: quadflow commands in fresh processes on a 15 s simulated tlog",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "git_commit": git_commit(),
        "machine": machine(), "args": {"methods": methods, "pinn": a.pinn, "repeat": a.repeat},
        "log": "paper mission, Table 1 vehicle, 15 s at 100 Hz, noise seed 0, noisy velocities, quadflow's tlog "
               "writer (benchmarks/logpath.py)",
        "figures": "drawn (the default command)",
    }
    with tempfile.TemporaryDirectory(prefix="quadflow-e2e-") as tmp:
        folder = Path(tmp)
        case = logpath.make_case(0, "tlog", folder / "log")
        log = str(case.path)
        out["log_size_MB"] = case.path.stat().st_size / 1e6
        imports = []
        for _ in range(a.repeat):
            r = _run([py, "-c", IMPORT_CODE], _env(None), a.timeout)
            line = [ln for ln in r.pop("_stdout").splitlines() if ln.startswith("IMPORT")]
            r["import_s"] = float(line[0].split()[1]) if line else None
            imports.append(r)
            print("import", r, flush=True)
        out["import"] = imports
        infos = []
        for _ in range(a.repeat):
            r = _run([py, "-m", "quadflow", "info", log], _env(None), a.timeout)
            r.pop("_stdout")
            infos.append(r)
            print("info", r, flush=True)
        out["info"] = infos
        out["identify"] = {}
        for m in methods:
            runs = []
            with tempfile.TemporaryDirectory(prefix="quadflow-numba-cache-") as cache:
                for i in range(1 + a.repeat):
                    rep = folder / f"report-{m}-{i}"
                    cmd = [py, "-m", "quadflow", "identify", log, "--methods", m, "-o", str(rep)]
                    if m == "pinn":
                        cmd += ["--pinn", a.pinn]
                    r = _run(cmd, _env(cache), a.timeout)
                    r.pop("_stdout")
                    r["cache"] = "cold" if i == 0 else "warm"
                    r.update(_report_times(rep, m))
                    runs.append(r)
                    print(m, r, flush=True)
            out["identify"][m] = {"command": f"quadflow identify LOG --methods {m}"
                                             + (f" --pinn {a.pinn}" if m == "pinn" else ""), "runs": runs}
    out["total_s"] = time.perf_counter() - t_all
    write_result(a.out, out, markdown(out))
    print(f"wrote {a.out} and {a.out.with_suffix('.md')} in {out['total_s']:.0f} s")
    failed = [m for m, d in out["identify"].items() if any(r["exit_code"] != 0 for r in d["runs"])]
    return 1 if failed else 0


def _s(x: Any) -> str:
    return "—" if x is None else f"{x:.3g}"


def markdown(o: dict[str, Any]) -> str:
    L = [f"# End to end: quadflow commands in fresh processes ({o['date']})", "",
         f"Log: {o['log']}; figures {o['figures']}. Machine: {o['machine']['note']}.", "",
         "| command | cache | wall [s] | fit (report) [s] | mission (report) [s] | status | exit | load before |",
         "|---|---|---|---|---|---|---|---|"]
    for r in o["import"]:
        L.append(f"| import quadflow (in process {_s(r.get('import_s'))} s) | — | {_s(r['wall_s'])} | — | — | — | "
                 f"{r['exit_code']} | {_s(r['load_1min_before'])} |")
    for r in o["info"]:
        L.append(f"| quadflow info LOG | — | {_s(r['wall_s'])} | — | — | — | {r['exit_code']} | "
                 f"{_s(r['load_1min_before'])} |")
    for d in o["identify"].values():
        for r in d["runs"]:
            L.append(f"| {d['command']} | {r['cache']} | {_s(r['wall_s'])} | {_s(r.get('fit_s'))} | "
                     f"{_s(r.get('mission_s'))} | {r.get('status') or '—'} | {r['exit_code']} | "
                     f"{_s(r['load_1min_before'])} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
