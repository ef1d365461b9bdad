"""Benchmark of quadflow's quadrotor FMU: build time and raw ``FmuPlant.step()`` rate on one core.

Run ``python benchmarks/bench_fmu.py [--steps N] [--repeats R]``; writes ``benchmarks/results/fmu.json`` (atomic)
and prints it. The step rate is the plain plant loop (no controller): ``plant.step(u, dt)`` with ``u`` a list of
4 floats, returning the 12 states as a list; the closed-loop target (>= 20,000 steps/s with the controller) leaves
the controller the rest of each step's time budget. For context the same steps of the numpy model
(``QuadModel.rk4_step``) are timed too, and, when quadflow.sources.cosim exists, a whole closed-loop
``fly("paper")`` on the FMU. Best of ``repeats`` runs (the machine may be shared: load is recorded).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.model import QuadModel  # noqa: E402
from quadflow.params import PX4_QUAD_X, TABLE1  # noqa: E402
from quadflow.sources.fmu import FmuPlant, build_fmu  # noqa: E402


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _gcc() -> str:
    try:
        return subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    except (OSError, IndexError):
        return "unknown"


def bench_build(repeats: int) -> dict[str, float]:
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            t0 = time.perf_counter()
            build_fmu(Path(tmp), force=True)
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        build_fmu(Path(tmp))
        cached = time.perf_counter() - t0
    return {"build_s_best": min(times), "build_s_median": float(np.median(times)), "cached_check_s": cached}


def bench_step(fmu: Path, dt: float, step_size: float, steps: int, repeats: int) -> dict[str, float]:
    hover = math.sqrt(9.81 * TABLE1.m / (4 * TABLE1.b))
    rng = np.random.default_rng(0)
    # collective-only variations around hover, in +e/-e pairs: level, and airborne for any number of steps
    cmds = [[hover + sign * 0.002 * float(e)] * 4 for e in rng.standard_normal(500) for sign in (1.0, -1.0)]
    best = math.inf
    with FmuPlant(fmu, start_values={"step_size": step_size}) as plant:
        for _ in range(repeats):
            plant.reset([0, 0, 50.0] + [0.0] * 9, TABLE1, PX4_QUAD_X)
            step = plant.step
            t0 = time.perf_counter()
            for i in range(steps):
                step(cmds[i % 1000], dt)
            best = min(best, time.perf_counter() - t0)
        z = plant.state[2]
    n_sub = max(1, math.ceil(dt / step_size * (1 - 1e-12)))
    return {"dt_s": dt, "step_size_s": step_size, "rk4_substeps": n_sub, "steps": steps,
            "steps_per_s": steps / best, "us_per_step": 1e6 * best / steps, "final_z_m": z}


def bench_numpy(dt: float, substeps: int, steps: int) -> dict[str, float]:
    model = QuadModel(PX4_QUAD_X)
    theta = TABLE1.groups()
    s = np.array([0, 0, 50.0] + [0.0] * 9)
    u = np.full(4, math.sqrt(9.81 * TABLE1.m / (4 * TABLE1.b)))
    t0 = time.perf_counter()
    for _ in range(steps):
        s = model.rk4_step(s, u, theta, dt, substeps)
    el = time.perf_counter() - t0
    return {"dt_s": dt, "rk4_substeps": substeps, "steps": steps, "steps_per_s": steps / el}


def bench_closed_loop(fmu: Path, repeats: int) -> dict[str, object] | None:
    """``cosim.fly("paper")`` on the FMU plant (controller + plant + Flight), when that module exists."""
    try:
        from quadflow.sources.cosim import fly
    except ImportError:
        return None
    best = math.inf
    with FmuPlant(fmu) as plant:
        for _ in range(repeats):
            t0 = time.perf_counter()
            flight = fly("paper", plant=plant, seed=1)
            best = min(best, time.perf_counter() - t0)
    return {"mission": "paper", "samples": flight.n, "fmu_step_size_s": 0.001, "steps_per_s": flight.n / best,
            "note": "whole fly() call: controller, FMU plant, noise and Flight construction"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100_000, help="plant steps per timed run (default 100000)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs; the best is kept (default 3)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "fmu.json")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        ap.error("--steps and --repeats must be >= 1")

    load_before = os.getloadavg()
    build = bench_build(args.repeats)
    fmu = build_fmu()
    step_runs = [bench_step(fmu, dt, h, args.steps, args.repeats)
                 for dt, h in ((0.01, 0.01), (0.01, 0.0025), (0.01, 0.001), (0.001, 0.001))]
    numpy_runs = [bench_numpy(0.01, 4, 2000)]
    closed_loop = bench_closed_loop(fmu, args.repeats)
    result = {
        "benchmark": "quadflow FMU build and raw FmuPlant.step rate (one core, no controller)",
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpu": _cpu(), "cores_visible": os.cpu_count(), "loadavg_before": load_before,
                    "loadavg_after": os.getloadavg(), "python": sys.version.split()[0],
                    "gcc": _gcc(), "note": "shared machine (~7 engineers on 2 cores): numbers are lower bounds"},
        "build": build,
        "fmu_step": step_runs,
        "numpy_model_step_for_context": numpy_runs,
        "closed_loop_fly": closed_loop,
    }
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
