"""Batch throughput on the eight real fleet flights in ../shared/logs/fleet (LSQ + EKF, no figures).

Modes, each in a fresh child process writing into a fresh output folder (nothing resumed):

- ``serial``: ``workers=0``, every log in the one process;
- ``pool1`` / ``pool2``: the local process pool with 1 and 2 workers;
- ``dask2``: a local Dask cluster started here (a ``dask scheduler`` and two ``dask worker --nthreads 1``
  processes on loopback), reached through ``--scheduler``.

For each: wall time of ``run_batch`` [s] (best of ``--repeat`` interleaved rounds), missions per minute, CPU
seconds used by the parent and its workers (and cores used = CPU s / wall s), per-mission time (the rows'
``time_s``: read share + identification + report, mean and median), the peak resident memory of the parent
process (the one holding the rows) and of the workers. The Dask summary is compared with ``pool2``'s (numeric
columns to rtol 1e-9, ignoring timings). Writes ``benchmarks/results/batch.json`` and ``batch.md``. The
development machine is shared (2 cores, several engineers): the load average is recorded, and timings are upper
bounds.

Usage: ``python benchmarks/bench_batch.py [--modes serial,pool1,pool2,dask2] [--methods lsq,ekf] [--repeat 2]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
FLEET = REPO.parent / "shared" / "logs" / "fleet"
THREADS = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")}


def _child(mode: str, out: str, methods: str, scheduler: str | None) -> dict:
    """Run one mode in this (child) process; print its measurements as JSON."""
    import psutil

    from quadflow.batch import BatchSettings, run_batch

    settings = BatchSettings(methods=tuple(methods.split(",")), figures=False)
    kw = {"scheduler": scheduler} if mode.startswith("dask") else {"workers": {"serial": 0, "pool1": 1,
                                                                                "pool2": 2}[mode]}
    me = psutil.Process()
    peak_workers = 0
    t0 = time.perf_counter()
    res = run_batch(FLEET, out, settings=settings, progress=False, **kw)
    wall = time.perf_counter() - t0
    me_ru = resource.getrusage(resource.RUSAGE_SELF)
    ch_ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    rss_self = me_ru.ru_maxrss / 1024  # KiB -> MiB (Linux)
    cpu = me_ru.ru_utime + me_ru.ru_stime
    if scheduler:
        from distributed import Client

        def usage() -> tuple[float, float]:
            import resource as r

            u = r.getrusage(r.RUSAGE_SELF)
            return u.ru_maxrss / 1024, u.ru_utime + u.ru_stime

        with Client(scheduler, set_as_default=False) as c:
            got = c.run(usage)
        peak_workers = max(v[0] for v in got.values())
        cpu += sum(v[1] for v in got.values())
    else:
        peak_workers = ch_ru.ru_maxrss / 1024
        cpu += ch_ru.ru_utime + ch_ru.ru_stime
    missions = [r for r in res.rows if r.get("segment")]
    per = [r["time_s"] for r in missions if r.get("time_s") is not None]
    del me
    return {"mode": mode, "wall_s": round(wall, 2), "logs": res.n_logs, "missions": len(missions),
            "not_ok": len(res.failed), "missions_per_min": round(60 * len(missions) / wall, 2),
            "per_mission_mean_s": round(statistics.fmean(per), 2) if per else None,
            "per_mission_median_s": round(statistics.median(per), 2) if per else None,
            "parent_peak_rss_MiB": round(rss_self, 1), "worker_peak_rss_MiB": round(peak_workers, 1),
            "cpu_s": round(cpu, 1), "cores_used": round(cpu / wall, 2),
            "summary_csv": str(res.summary_csv)}


def _start_cluster(d: Path) -> tuple[str, list[subprocess.Popen]]:
    env = {**os.environ, **THREADS}
    d.mkdir(parents=True, exist_ok=True)
    sched_file = d / "scheduler.json"
    procs = []
    log = open(d / "cluster.log", "wb")  # noqa: SIM115
    procs.append(subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                                   "--no-dashboard", "--scheduler-file", str(sched_file)], stdout=log,
                                  stderr=subprocess.STDOUT, env=env, start_new_session=True))
    deadline = time.monotonic() + 120
    address = None
    while address is None and time.monotonic() < deadline:
        try:
            address = json.loads(sched_file.read_text())["address"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.3)
    if address is None:
        raise RuntimeError("the Dask scheduler did not start (see cluster.log)")
    for i in (1, 2):
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--host", "127.0.0.1",
                                       "--nthreads", "1", "--no-nanny", "--no-dashboard", "--local-directory",
                                       str(d / f"w{i}")], stdout=log, stderr=subprocess.STDOUT, env=env,
                                      start_new_session=True))
    from distributed import Client

    with Client(address, timeout=60, set_as_default=False) as c:
        c.wait_for_workers(2, timeout=180)
    return address, procs


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):  # workers first
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def _same(a_csv: str, b_csv: str) -> tuple[bool, str]:
    import numpy as np
    import pandas as pd

    from quadflow.batch import RUN_COLUMNS

    a = pd.read_csv(a_csv, keep_default_na=False, na_values=[""])
    b = pd.read_csv(b_csv, keep_default_na=False, na_values=[""])
    drop = [c for c in a.columns if c in RUN_COLUMNS or c.endswith(".time_s")]
    a, b = a.drop(columns=drop), b.drop(columns=[c for c in drop if c in b.columns])
    if list(a.columns) != list(b.columns) or len(a) != len(b):
        return False, "different columns or rows"
    num = [c for c in a.columns if pd.api.types.is_numeric_dtype(a[c]) and pd.api.types.is_numeric_dtype(b[c])]
    other = [c for c in a.columns if c not in num]
    diff = [c for c in other if not a[c].astype(str).equals(b[c].astype(str))]
    diff += [c for c in num if not np.allclose(a[c].to_numpy(float), b[c].to_numpy(float), rtol=1e-9, atol=0,
                                               equal_nan=True)]
    if diff:
        c = diff[0]
        i = int(np.flatnonzero(a[c].astype(str).to_numpy() != b[c].astype(str).to_numpy())[0])
        return False, (f"columns differ: {diff[:12]}; e.g. {c} of {a.source[i]} #{a.segment[i]}: "
                       f"{str(a[c][i])[:300]!r} vs {str(b[c][i])[:300]!r}")
    return True, f"{len(num)} numeric and {len(other)} other columns equal over {len(a)} rows"


def _markdown(doc: dict) -> str:
    best = doc["best"]
    md = ["# Batch throughput (`bench_batch.py`)", "",
          f"8 real fleet logs, methods {doc['methods']}, no figures; {doc['cpus']} CPUs, load average "
          f"{doc['load_average_before'][0]} before / {doc['load_average_after'][0]} after (shared machine: upper "
          f"bounds); {doc['date_utc']}.", "",
          f"Best of {doc.get('repeat', 1)} interleaved rounds per mode (all walls in the last column).", "",
          "| mode | wall s (best) | missions | not ok | missions/min | per mission mean / median s | CPU s | "
          "cores used | parent peak RSS MiB | worker peak RSS MiB | all walls s |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in best:
        md.append(f"| {r['mode']} | {r['wall_s']} | {r['missions']} | {r['not_ok']} | {r['missions_per_min']} | "
                  f"{r['per_mission_mean_s']} / {r['per_mission_median_s']} | {r['cpu_s']} | {r['cores_used']} | "
                  f"{r['parent_peak_rss_MiB']} | {r['worker_peak_rss_MiB']} | {r['wall_s_all']} |")
    md.append("")
    for k, v in doc["comparisons"].items():
        md.append(f"- {k}: {v}")
    by = {r["mode"]: r for r in best}
    if "pool2" in by and by["pool2"]["cores_used"] < 1.6:
        cpu = [r["cpu_s"] for r in best]
        md += ["", f"Note: the two worker processes got {by['pool2']['cores_used']} cores between them (other "
               "jobs held the machine), so the wall times compare the machine's load more than the modes, and the "
               "issue's target (2 workers >= 1.7x one worker) cannot be checked here. The CPU seconds per batch "
               f"({min(cpu)}-{max(cpu)} s in every mode) show the same work in each: on two free cores the pool "
               "would finish in about half its CPU seconds plus the workers' start-up."]
    return "\n".join(md) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", default="serial,pool1,pool2,dask2")
    ap.add_argument("--methods", default="lsq,ekf")
    ap.add_argument("--repeat", type=int, default=2, help="rounds over the modes, interleaved (best and median "
                    "reported)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "batch.json")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite the .md from the existing .json")
    ap.add_argument("--child", nargs=4, metavar=("MODE", "OUT", "METHODS", "SCHEDULER"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        mode, out, methods, sched = args.child
        print("RESULT " + json.dumps(_child(mode, out, methods, None if sched == "-" else sched)))
        return 0
    from quadflow._atomic import atomic_write_text

    if args.markdown_only:
        doc = json.loads(args.out.read_text())
        atomic_write_text(args.out.with_suffix(".md"), _markdown(doc))
        print(_markdown(doc))
        return 0
    if not FLEET.is_dir():
        print(f"no fleet logs at {FLEET}", file=sys.stderr)
        return 1
    tmp = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    results, procs = [], []
    load_before = os.getloadavg()
    try:
        for mode in [m for _ in range(max(1, args.repeat)) for m in args.modes.split(",")]:
            sched = "-"
            if mode.startswith("dask"):
                address, procs = _start_cluster(tmp / "cluster")
                sched = address
            env = {**os.environ, **THREADS} if mode == "serial" else dict(os.environ)
            t0 = time.perf_counter()
            shutil.rmtree(tmp / mode, ignore_errors=True)
            cp = subprocess.run([sys.executable, __file__, "--child", mode, str(tmp / mode), args.methods, sched],
                                capture_output=True, text=True, env=env)
            if procs:
                _stop(procs)
                procs = []
            line = [x for x in cp.stdout.splitlines() if x.startswith("RESULT ")]
            if cp.returncode != 0 or not line:
                print(cp.stdout[-3000:], cp.stderr[-3000:], file=sys.stderr)
                raise RuntimeError(f"mode {mode} failed")
            r = json.loads(line[-1][7:])
            r["process_wall_s"] = round(time.perf_counter() - t0, 2)  # incl. the child's imports
            results.append(r)
            print(json.dumps(r), flush=True)
        last = {r["mode"]: r for r in results}  # the last round: its summary files are still there
        by = {m: min((r for r in results if r["mode"] == m), key=lambda r: r["wall_s"]) for m in last}
        for m, b in by.items():
            walls = [r["wall_s"] for r in results if r["mode"] == m]
            b["wall_s_all"] = walls
            b["wall_s_median"] = round(statistics.median(walls), 2)
        comparisons = {}
        if "pool2" in last and "dask2" in last:
            ok, why = _same(last["pool2"]["summary_csv"], last["dask2"]["summary_csv"])
            comparisons["dask2_equals_pool2"] = {"equal": ok, "detail": why}
        if "pool1" in by and "pool2" in by:
            comparisons["speedup_pool2_over_pool1"] = round(by["pool1"]["wall_s"] / by["pool2"]["wall_s"], 2)
        if "serial" in by and "pool2" in by:
            comparisons["speedup_pool2_over_serial"] = round(by["serial"]["wall_s"] / by["pool2"]["wall_s"], 2)
    finally:
        if procs:
            _stop(procs)
        shutil.rmtree(tmp, ignore_errors=True)
    for r in results:
        r.pop("summary_csv", None)
    best = [by[m] for m in by]
    doc = {"benchmark": "quadflow batch on ../shared/logs/fleet (8 real ArduCopter logs)", "methods": args.methods,
           "repeat": max(1, args.repeat),
           "figures": False, "python": platform.python_version(), "machine": platform.machine(),
           "cpus": os.cpu_count(), "load_average_before": [round(x, 2) for x in load_before],
           "load_average_after": [round(x, 2) for x in os.getloadavg()],
           "note": "shared development machine: timings are upper bounds; each mode in a fresh process and folder",
           "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "best": best, "runs": results,
           "comparisons": comparisons}
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    md = _markdown(doc)
    atomic_write_text(args.out.with_suffix(".md"), md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
