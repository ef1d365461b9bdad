"""Closed-loop co-simulation speed: master steps per second on one core.

Runs ``quadflow.sources.cosim.fly("paper", duration=60)`` (the 15 s paper mission, then hover, at 100 Hz = 6000
closed-loop steps: controller + plant step + bookkeeping, plus building the reference and the Flight; the Python
plant flies the 15 s only) with

- the Python plant (``PythonPlant()``, numpy RK4, one substep per step),
- quadflow's FMU through fmpy (``FmuPlant``) with one RK4 substep per step (``step_size = dt``) and with its
  default 1 ms substeps (10 per step), when ``quadflow.sources.fmu`` exists,
- a null plant (returns the state unchanged) to isolate the master + controller cost,

and the per-step cost of :meth:`quadflow.control.Controller.command` alone. Best of ``--repeat`` runs (the
machine is shared: the best run is the least disturbed one). Pinned to one core when the OS allows.
Writes ``benchmarks/results/cosim.json`` (atomic) and prints a summary.

Usage: ``python benchmarks/bench_cosim.py [--repeat 5] [--out PATH]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadflow._atomic import atomic_write_text  # noqa: E402
from quadflow.control import PAPER, Controller  # noqa: E402
from quadflow.params import PLUS_PAPER, TABLE1  # noqa: E402
from quadflow.sources.cosim import PythonPlant, fly  # noqa: E402

TARGET_FMU_STEPS_PER_S = 20_000


class NullPlant:
    """Returns the state it was given: the master + controller cost without any dynamics."""

    source_kind = "python_model"

    def reset(self, s0, params, layout):
        self._s = list(s0)

    def step(self, u, dt):
        return self._s

    def close(self):
        pass


def _best_rate(make_plant, repeat: int, duration: float = 60.0) -> dict:
    n_steps = int(round(duration / 0.01))
    times = []
    for _ in range(repeat):
        plant = make_plant()
        try:
            t0 = time.perf_counter()
            fly("paper", plant=plant, noise={}, duration=duration)
            times.append(time.perf_counter() - t0)
        finally:
            plant.close()
    best = min(times)
    return {"steps": n_steps, "best_s": best, "median_s": sorted(times)[len(times) // 2],
            "steps_per_s": n_steps / best, "us_per_step": 1e6 * best / n_steps}


def _controller_rate(repeat: int) -> dict:
    ref = PAPER.reference(1500, 0.01).rows()
    c = Controller(TABLE1, PLUS_PAPER, dt=0.01)
    s = [0.1, -0.1, 1.0, 0.2, 0.1, 0.0, 0.05, -0.03, 0.4, 0.1, -0.2, 0.05]
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for r in ref:
            c.command(s, r)
        best = min(best, time.perf_counter() - t0)
    return {"calls": len(ref), "us_per_call": 1e6 * best / len(ref), "calls_per_s": len(ref) / best}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "cosim.json")
    args = ap.parse_args(argv)
    pinned = None
    if hasattr(os, "sched_setaffinity"):
        try:
            cpu = min(os.sched_getaffinity(0))
            os.sched_setaffinity(0, {cpu})
            pinned = cpu
        except OSError:
            pass
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    res: dict = {
        "benchmark": ("closed-loop co-simulation, paper mission at 100 Hz (60 s = 6000 steps; python plant 15 s = "
                      "1500 steps), best of repeats, whole fly() call"),
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                    "processor": platform.processor(), "cpu_count": os.cpu_count(), "pinned_cpu": pinned,
                    "loadavg_before": load_before},
        "repeat": args.repeat,
        "target_fmu_steps_per_s": TARGET_FMU_STEPS_PER_S,
        "controller": _controller_rate(args.repeat),
        "null_plant": _best_rate(NullPlant, args.repeat),
        "python_plant": _best_rate(PythonPlant, args.repeat, duration=15.0),
    }
    if importlib.util.find_spec("quadflow.sources.fmu") is not None:
        from quadflow.sources import fmu

        path = fmu.build_fmu()
        res["fmu_path"] = str(path)
        res["fmu_plant_1_substep"] = _best_rate(lambda: fmu.FmuPlant(path, start_values={"step_size": 0.01}),
                                                args.repeat)
        res["fmu_plant_default_1ms_substeps"] = _best_rate(lambda: fmu.FmuPlant(path), args.repeat)
        res["fmu_meets_target"] = res["fmu_plant_1_substep"]["steps_per_s"] >= TARGET_FMU_STEPS_PER_S
    else:
        res["fmu_plant_1_substep"] = None
        res["note_fmu"] = "quadflow.sources.fmu not present: FMU plant not measured"
    res["machine"]["loadavg_after"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    res["note"] = ("shared machine (2 cores, several engineers running tests): numbers are lower bounds; "
                   "fly() timings include building the reference, the Flight and its validation")
    atomic_write_text(args.out, json.dumps(res, indent=2) + "\n")
    print(f"controller.command: {res['controller']['us_per_call']:.2f} us/call")
    for key in ("null_plant", "python_plant", "fmu_plant_1_substep", "fmu_plant_default_1ms_substeps"):
        r = res.get(key)
        if r:
            print(f"{key:32s} {r['steps_per_s']:10.0f} steps/s  ({r['us_per_step']:.1f} us/step)")
    print(f"load average before/after: {load_before} / {res['machine']['loadavg_after']}  (shared machine)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
