"""Regenerate the sample logs in this folder from quadflow's own co-simulation (see README.md).

    python logs/make_samples.py                  # writes logs/sample_ardupilot.tlog, .bin, sample_px4.ulg
    python logs/make_samples.py --out /tmp/x     # somewhere else
    python logs/make_samples.py --check          # also read each file back with quadflow's reader

The flight: mission "paper" (take-off, climb to 2 m, figure-eight, yaw sweep, heave) extended to 20 s of hover
at 100 Hz, closed loop on the quadflow Python model with the paper's Table 1 parameters, multisine excitation
of 2 % RMS on each motor from t = 2 s (0.5-8 Hz, seed 0); flown once with the ArduPilot quad X layout (tlog and
DataFlash) and once with the PX4 quad X layout (ULog; the same geometry, so the same trajectory). The true
states are written as the autopilot's estimate (no measurement noise). Everything is seeded: the same library
versions on the same machine give byte-identical files.

Exit status: 0 written (and read back with --check), 1 a file failed (too large, or unreadable with --check),
2 usage error.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from quadflow import Flight

try:  # run from a checkout without installing quadflow
    import quadflow  # noqa: F401
except ModuleNotFoundError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MAX_BYTES = 1_000_000
"""Each sample log must stay below this size (they are committed to the repository)."""


def _fly(layout_name: str, rate: float, duration: float, seed: int) -> Flight:
    from quadflow.control import Excitation
    from quadflow.params import TABLE1, get_layout
    from quadflow.sources.cosim import fly

    exc = Excitation(kind="multisine", amplitude=0.02, f_min=0.5, f_max=min(8.0, 0.4 * rate), n_freqs=12,
                     t_start=2.0, seed=seed)
    return fly("paper", layout=get_layout(layout_name), params=TABLE1, dt=1.0 / rate, duration=duration,
               noise={}, seed=seed, excitation=exc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, help="output folder")
    ap.add_argument("--rate", type=float, default=100.0, help="sample rate [Hz] (default 100)")
    ap.add_argument("--duration", type=float, default=20.0, help="flight length [s] (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="excitation seed (default 0)")
    ap.add_argument("--check", action="store_true", help="read every file back with quadflow.sources.logs")
    args = ap.parse_args(argv)
    if not (args.rate > 0 and args.duration > 0 and args.seed >= 0):
        ap.error("--rate and --duration must be > 0, --seed >= 0")

    from quadflow.errors import QuadflowError
    from quadflow.writers import write_dataflash, write_tlog, write_ulog

    try:
        ardu = _fly("ardupilot_quad_x", args.rate, args.duration, args.seed)
        px4 = _fly("px4_quad_x", args.rate, args.duration, args.seed)
        written = [
            (write_tlog(ardu, args.out / "sample_ardupilot.tlog", autopilot="ardupilot"), ardu),
            (write_dataflash(ardu, args.out / "sample_ardupilot.bin"), ardu),
            (write_ulog(px4, args.out / "sample_px4.ulg"), px4),
        ]
    except QuadflowError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    failed = 0
    shas: list[str] = []
    for path, fl in written:
        size = path.stat().st_size
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        status = "ok" if size < MAX_BYTES else f"TOO LARGE (limit {MAX_BYTES} B)"
        failed += size >= MAX_BYTES
        print(f"{path.name}: {size} B, {fl.n} samples at {fl.meta.sample_rate:g} Hz: {status}")
        shas.append(f"{sha}  {path.name}")
    print("SHA-256 (for README.md):\n" + "\n".join(shas))
    if args.check:
        from quadflow.sources.logs import read_log

        for path, fl in written:
            try:
                back = read_log(path)
            except QuadflowError as e:
                print(f"{path.name}: read back FAILED: {e}", file=sys.stderr)
                failed += 1
                continue
            b = back[0]
            n = min(b.n, fl.n)
            du = float(abs(b.U[:n] - fl.U[:n]).max())
            dx = float(abs(b.S[:n, :6] - fl.S[:n, :6]).max())
            print(f"{path.name}: read back {len(back)} segment(s), {b.n} samples at {b.meta.sample_rate:g} Hz, "
                  f"layout {b.meta.layout.name}; max |du| {du:.2e}, max |dpos|,|dvel| {dx:.2e}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
