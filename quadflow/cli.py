"""The ``quadflow`` command line: a thin layer over library functions.

Exit codes: 0 success; 1 some input failed (the message names it); 2 usage error (argparse).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import ConfigError, QuadflowError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _kv_floats(text: str, what: str) -> dict[str, float]:
    """Parse ``a=1,b=2`` into a dict of floats."""
    out: dict[str, float] = {}
    if not text:
        return out
    for item in text.split(","):
        if "=" not in item:
            raise ConfigError(f"{what}: expected name=value pairs separated by commas, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ConfigError(f"{what}: value of {k.strip()!r} is not a number: {v!r}") from None
    return out


def _methods(text: str) -> list[str]:
    from .identify import METHODS

    ms = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in ms if m not in METHODS]
    if bad or not ms:
        raise argparse.ArgumentTypeError(f"unknown method(s) {bad or text!r}; choose from {list(METHODS)}")
    return ms


def _known(text: str) -> dict[str, float]:
    from .identify.base import Prior

    try:
        return dict(Prior.build(_kv_floats(text, "--known"), None, None).known)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _noise(text: str) -> dict[str, float]:
    try:
        return _kv_floats(text, "--noise")
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _fraction(lo: float, hi: float) -> Any:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"must be within [{lo}, {hi}], got {v}")
        return v
    return parse


def _pinn_config(args: argparse.Namespace) -> Any:
    if args.gamma is None and args.pinn == "default":
        return None
    from .identify.pinn import PINNConfig

    base = {"default": PINNConfig, "fast": PINNConfig.fast, "paper": PINNConfig.paper}[args.pinn]()
    return base if args.gamma is None else base.with_(gamma=args.gamma)


# ---------------------------------------------------------------------------------------------- commands
def cmd_simulate(args: argparse.Namespace) -> int:
    from .params import TABLE1, get_layout
    from .sources.cosim import DEFAULT_NOISE, fly

    noise = dict(DEFAULT_NOISE) if args.noise is None else args.noise
    params = TABLE1 if not args.params else TABLE1.replace(**_kv_floats(args.params, "--params"))
    layout = get_layout(args.layout)
    kw = dict(params=params, layout=layout, dt=args.dt, duration=args.duration, noise=noise, seed=args.seed)
    if args.plant == "python":
        flight = fly(args.mission, **kw)
    else:
        from .sources.fmu import FmuPlant, build_fmu

        path = Path(args.fmu) if args.fmu else build_fmu()
        with FmuPlant(path, mapping=args.mapping) as plant:
            flight = fly(args.mission, plant=plant, **kw)
    out = flight.save(args.output)
    print(f"{flight}\nwritten to {out}")
    return EXIT_OK


def cmd_build_fmu(args: argparse.Namespace) -> int:
    from .sources.fmu import build_fmu

    path = build_fmu(args.output, force=args.force)
    print(path)
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    from .sources.logs import format_info, inspect_log

    print(format_info(inspect_log(args.log)))
    return EXIT_OK


def cmd_ingest(args: argparse.Namespace) -> int:
    from .sources.logs import ingest

    paths = ingest(args.log, args.output, **({"rate": args.rate} if args.rate is not None else {}))
    for p in paths:
        print(p)
    return EXIT_OK


def _identify_and_write(flights: list[Any], args: argparse.Namespace, out_root: Path | None) -> int:
    from .pipeline import identify_and_report, mission_text

    configs = {}
    pc = _pinn_config(args)
    if pc is not None:
        configs["pinn"] = pc
    done = identify_and_report(flights, out_root, figures=not args.no_figures, methods=args.methods,
                               known=args.known or None, configs=configs, convention=args.convention,
                               holdout=args.holdout)
    failed = 0
    for rep, where in done:
        print(mission_text(rep))
        if rep.failures or not rep.results:
            failed += 1
        if where is not None:
            print(f"report written to {where}")
    if args.json:
        print(json.dumps({"reports": [str(w / "report.json") for _, w in done if w is not None]}))
    return EXIT_FAILED if failed else EXIT_OK


def cmd_identify(args: argparse.Namespace) -> int:
    from .pipeline import load_source

    if (args.source is None) == (args.mission is None):
        print("quadflow identify: error: give either a SOURCE (Flight file or log) or --mission NAME",
              file=sys.stderr)
        return EXIT_USAGE
    if args.source is not None:
        flights = load_source(args.source)
    else:
        from .sources.cosim import fly

        if args.plant == "fmu":
            from .sources.fmu import FmuPlant, build_fmu

            with FmuPlant(build_fmu()) as plant:
                flights = [fly(args.mission, plant=plant, seed=args.seed)]
        else:
            flights = [fly(args.mission, seed=args.seed)]
    if args.output:
        out = Path(args.output)
    else:
        stem = Path(args.source).name.replace(".", "_") if args.source else f"cosim_{args.mission}"
        out = Path("quadflow-reports") / stem
    return _identify_and_write(flights, args, out)


def cmd_demo(args: argparse.Namespace) -> int:
    from .pipeline import fly_paper_mission_on_fmu

    print("building quadflow's FMU and flying the paper mission in closed loop (fmpy co-simulation) ...")
    flight = fly_paper_mission_on_fmu(seed=args.seed)
    print(flight)
    return _identify_and_write([flight], args, Path(args.output))


# ---------------------------------------------------------------------------------------------- parser
def _add_identify_options(p: argparse.ArgumentParser, *, default_output: str | None) -> None:
    p.add_argument("--methods", type=_methods, default="lsq,ekf,pinn",
                   help="comma-separated methods (lsq, ekf, pinn)")
    p.add_argument("--known", type=_known, default={}, help="known parameters, e.g. m=0.65,d=0.165 (default: each method's "
                   "own: the EKF takes m and d from a simulation's truth, as in the paper; the PINN is told nothing)")
    p.add_argument("--gamma", type=_fraction(0.0, 1.0), default=None, help="PINN physics weight in [0, 1]")
    p.add_argument("--pinn", choices=("default", "fast", "paper"), default="default",
                   help="PINN configuration: default (windowed, integrated residual), fast (small budget), "
                   "paper (the paper's one 4x80 tanh network over the record, as a baseline)")
    p.add_argument("--convention", choices=("integral", "paper"), default="integral",
                   help="index convention: true integrals (default) or the paper's sums over samples")
    p.add_argument("--holdout", type=_fraction(0.0, 0.5), default=0.2,
                   help="fraction of the flight held out for the free-run prediction (0..0.5, default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the co-simulation measurement noise")
    p.add_argument("-o", "--output", default=default_output,
                   help="report directory" + ("" if default_output else " (default: quadflow-reports/<source>)"))
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument("--json", action="store_true", help="print the report paths as JSON at the end")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="quadflow", description="Identify quadrotor dynamics from flight data "
                                     "(PINN, EKF, least squares) - PX4/ArduPilot logs or FMU co-simulation.")
    parser.add_argument("--version", action="version", version=f"quadflow {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="main job: fly the paper mission on quadflow's FMU, identify, report")
    _add_identify_options(p, default_output="quadflow-demo")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("simulate", help="fly a mission in closed-loop co-simulation and save the Flight")
    p.add_argument("--mission", default="paper", help="paper, hover_steps, or a trajectory CSV (t,x,y,z[,psi])")
    p.add_argument("--plant", choices=("fmu", "python"), default="fmu",
                   help="step an FMU with fmpy (default) or the Python model")
    p.add_argument("--fmu", default=None, help="FMU file (default: build quadflow's own)")
    p.add_argument("--mapping", default=None, help="variable-name mapping JSON for another quadrotor FMU")
    p.add_argument("--layout", default="plus", help="rotor layout preset (plus, px4_quad_x, ardupilot_quad_x, ...)")
    p.add_argument("--params", default="", help="override Table 1 parameters, e.g. m=1.2,b=8")
    p.add_argument("--noise", type=_noise, default=None, help="noise sigma per channel, e.g. x=0.05,phi=0.01 (default: paper)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dt", type=float, default=0.01, help="communication step [s]")
    p.add_argument("--duration", type=float, default=None, help="flight length [s] (default: the mission's)")
    p.add_argument("-o", "--output", required=True, help="output Flight file (.npz)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("identify", help="identify a Flight file, a log, or a co-simulation run")
    p.add_argument("source", nargs="?", default=None, help="Flight file (.npz) or log (.tlog .bin .log .ulg)")
    p.add_argument("--mission", default=None, help="instead of SOURCE: fly this mission in co-simulation")
    p.add_argument("--plant", choices=("fmu", "python"), default="fmu", help="plant for --mission")
    _add_identify_options(p, default_output=None)
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("info", help="what a log holds: messages, rates, airborne segments, references")
    p.add_argument("log")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("ingest", help="read a log and write each airborne segment as a Flight file")
    p.add_argument("log")
    p.add_argument("-o", "--output", default=".", help="output folder")
    p.add_argument("--rate", type=float, default=None, help="resampling rate [Hz] (default: from the data)")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("build-fmu", help="build quadflow's quadrotor FMU from its C sources")
    p.add_argument("-o", "--output", default=None, help="output folder (default: build/fmu)")
    p.add_argument("--force", action="store_true", help="rebuild even when up to date")
    p.set_defaults(func=cmd_build_fmu)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except QuadflowError as e:
        print(f"quadflow {args.command}: error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:  # a file system problem outside quadflow's own writers
        where = f"{e.filename}: " if e.filename else ""
        print(f"quadflow {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
