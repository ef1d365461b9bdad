"""The ``quadflow`` command line: a thin layer over library functions.

Exit codes (:class:`ExitCode`): 0 success; 1 an input failed or identification failed in a mission (the message
names the file and the problem); 2 usage error (argparse); 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable, Sequence
from enum import IntEnum
from pathlib import Path
from typing import Any

from .errors import ConfigError, OutputRefused, QuadflowError


class ExitCode(IntEnum):
    """The exit status of a ``quadflow`` command (the README's table)."""

    OK = 0
    """Success (a method that ran but did not converge is not a failure)."""
    FAILED = 1
    """An input failed (unreadable, missing, refused output folder) or identification failed in a mission."""
    USAGE = 2
    """The command line is wrong (argparse's own code)."""
    INTERRUPTED = 130
    """Ctrl-C (128 + SIGINT)."""


EXIT_OK, EXIT_FAILED, EXIT_USAGE = ExitCode.OK, ExitCode.FAILED, ExitCode.USAGE


class UsageError(Exception):
    """A command line that parsed but is wrong as a whole (e.g. a --config setting for a method not run): one line,
    exit 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``quadflow identify: error: argument --holdout: ... (see quadflow identify
    --help)``, exit 2; the usage block is left to ``--help``."""

    def error(self, message: str) -> Any:  # argparse's signature: NoReturn
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see: {self.prog} --help)\n")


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
    if not ms:
        raise argparse.ArgumentTypeError(f"no method given; choose one or more of {list(METHODS)}, comma-separated")
    bad = [m for m in ms if m not in METHODS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown method(s) {bad}; choose from {list(METHODS)}")
    return ms


def _known(text: str) -> dict[str, float]:
    from .identify.base import Prior

    try:
        return dict(Prior.build(_kv_floats(text, "--known"), None, None).known)
    except ConfigError as e:  # argparse names the option itself
        raise argparse.ArgumentTypeError(str(e).removeprefix("--known: ")) from None


def _noise(text: str) -> dict[str, float]:
    try:
        return _kv_floats(text, "--noise")
    except ConfigError as e:  # argparse names the option itself
        raise argparse.ArgumentTypeError(str(e).removeprefix("--noise: ")) from None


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


def _positive(unit: str) -> Any:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (v > 0 and v < float("inf")):
            raise argparse.ArgumentTypeError(f"must be a finite number > 0 [{unit}], got {text}")
        return v
    return parse


def _setting_value(text: str) -> Any:
    """A --config value: JSON (numbers, true/false/null, lists, objects, quoted strings), Python's True/False/None,
    or else the text itself (a plain word such as ``numpy``)."""
    try:
        return json.loads(text)
    except ValueError:
        pass
    return {"True": True, "False": False, "None": None}.get(text, text)


def _config_item(text: str) -> tuple[str, str, Any]:
    """``METHOD.NAME=VALUE`` -> (method, name, value), the name and value checked by the method's config."""
    from .pipeline import CONFIG_CLASSES, method_config

    head, eq, raw = text.partition("=")
    method, dot, name = head.strip().partition(".")
    if not eq or not dot or not method or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected METHOD.NAME=VALUE, e.g. ekf.q_vel=0.01 (methods: "
                                         f"{', '.join(sorted(CONFIG_CLASSES))})")
    if method not in CONFIG_CLASSES:
        raise argparse.ArgumentTypeError(f"{text!r}: unknown method {method!r}; choose from "
                                         f"{', '.join(sorted(CONFIG_CLASSES))}")
    value = _setting_value(raw.strip())
    try:
        method_config(method, {name.strip(): value})
    except ConfigError as e:
        raise argparse.ArgumentTypeError(f"{text}: {e}") from None
    return method, name.strip(), value


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {n}")
    return n


def _pinn_config(args: argparse.Namespace) -> Any:
    if args.gamma is None and args.pinn == "default":
        return None
    from .identify.pinn import PINNConfig

    makers: dict[str, Callable[[], PINNConfig]] = {"default": PINNConfig, "fast": PINNConfig.fast,
                                                   "paper": PINNConfig.paper}
    base = makers[args.pinn]()
    return base if args.gamma is None else base.with_(gamma=args.gamma)


def _method_configs(args: argparse.Namespace) -> dict[str, Any]:
    """Method name -> config object: the PINN's from --pinn/--gamma, then every ``--config METHOD.NAME=VALUE`` on
    top (a later one for the same name wins). A setting for a method --methods does not run is a usage error."""
    from .pipeline import method_config

    configs: dict[str, Any] = {}
    pc = _pinn_config(args)
    if pc is not None:
        configs["pinn"] = pc
    given: dict[str, dict[str, Any]] = {}
    for method, name, value in getattr(args, "config", None) or []:
        given.setdefault(method, {})[name] = value
    idle = [m for m in given if m not in args.methods]
    if idle:
        shown = " ".join(f"--config {m}.{k}=..." for m in idle for k in given[m])
        raise UsageError(f"argument {shown}: {', '.join(idle)} is not among --methods "
                         f"{','.join(args.methods)}; add it to --methods or drop the setting")
    for method, settings in given.items():
        try:
            configs[method] = method_config(method, settings, base=configs.get(method))
        except ConfigError as e:
            items = " ".join(f"--config {method}.{k}={v!r}" for k, v in settings.items())
            raise UsageError(f"argument {items}: {e}") from None
    return configs


def _add_fmu_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fmu", default=None, help="FMU file to fly (default: build quadflow's own)")
    p.add_argument("--mapping", default=None,
                   help="variable mapping JSON for another quadrotor FMU (examples: quadflow/sources/fmu/mappings/)")
    p.add_argument("--params", default="", help="parameters to set, e.g. m=1.2,b=8 (the FMU's own values are kept "
                   "otherwise; the Python model's are Table 1's)")


def _cosim_flight(args: argparse.Namespace, mission: str, **kw: Any) -> Any:
    """Fly ``mission`` on the FMU (``--fmu``/``--mapping``/``--params``) or the Python model (``--plant python``)."""
    from .params import TABLE1
    from .sources.cosim import fly, fly_fmu

    given = _kv_floats(args.params, "--params") if getattr(args, "params", "") else {}
    if getattr(args, "plant", "fmu") == "python":
        return fly(mission, params=TABLE1.replace(**given), **kw)
    return fly_fmu(mission, fmu=getattr(args, "fmu", None), mapping=getattr(args, "mapping", None),
                   params=given or None, **kw)


# ---------------------------------------------------------------------------------------------- commands
def cmd_simulate(args: argparse.Namespace) -> int:
    from ._atomic import check_file_replaceable
    from .params import get_layout
    from .sources.cosim import DEFAULT_NOISE

    check_file_replaceable(args.output, force=args.force)  # before flying: an existing non-Flight file is kept

    noise = dict(DEFAULT_NOISE) if args.noise is None else args.noise
    layout = get_layout(args.layout) if args.layout else None  # None: the FMU's own (Python model: plus)
    flight = _cosim_flight(args, args.mission, layout=layout, dt=args.dt, duration=args.duration, noise=noise,
                           seed=args.seed)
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

    paths = ingest(args.log, args.output, force=args.force, **({"rate": args.rate} if args.rate is not None else {}))
    for p in paths:
        print(p)
    return EXIT_OK


_CONFIG_NAMED = re.compile(r"\b(EKF|PINN|LSQ|Rotation)Config\.([A-Za-z_][A-Za-z0-9_*]*)")
_CONFIG_METHOD = {"EKF": "ekf", "PINN": "pinn", "LSQ": "lsq", "Rotation": "rotation"}


def config_hints(texts: Sequence[str]) -> list[str]:
    """For messages that name a config field (``EKFConfig.r_floor_*``): one line per method saying how to set it on
    the command line (``--config ekf.r_floor_att=VALUE``)."""
    import fnmatch

    from .pipeline import config_settings

    named: dict[str, list[str]] = {}
    for text in texts:
        if "--config" in str(text):  # the message already says how to set it
            continue
        for cls, fieldname in _CONFIG_NAMED.findall(str(text)):
            named.setdefault(_CONFIG_METHOD[cls], []).append(fieldname)
    hints = []
    for method, names in named.items():
        try:
            allowed = config_settings(method)
        except QuadflowError:
            continue
        real = [a for n in dict.fromkeys(names) for a in allowed if fnmatch.fnmatchcase(a, n)]
        if real:
            hints.append(f"hint: the {method} settings named above are set on the command line with --config "
                         f"{method}.NAME=VALUE, e.g. --config {method}.{real[0]}={_example(method, real[0])}")
    return hints


def _example(method: str, name: str) -> str:
    """A value to show in a hint: twice the default for a positive number, else the default."""
    from .pipeline import config_defaults

    v = config_defaults(method).get(name)
    if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
        return f"{2 * v:g}"
    return json.dumps(v) if isinstance(v, (bool, int, float, str)) or v is None else "VALUE"


def _identify_and_write(flights: list[Any], args: argparse.Namespace, out_root: Path | None) -> int:
    from .identify.base import FitStatus
    from .pipeline import identify_and_report, mission_text

    configs = args.method_configs
    done = identify_and_report(flights, out_root, figures=not args.no_figures, force=args.force,
                               methods=args.methods, known=args.known or None, configs=configs,
                               convention=args.convention, holdout=args.holdout)
    failed = []
    for rep, where in done:
        print(mission_text(rep))
        for hint in config_hints([*(r.message for r in rep.results.values()), *rep.failures.values(),
                                  *(w for r in rep.results.values() for w in r.warnings)]):
            print(hint)
        # a mission fails when any requested method failed: raised (failures) or returned no estimate
        if rep.failures or not rep.results or any(r.status == FitStatus.FAILED for r in rep.results.values()):
            failed.append(rep.name)
        if where is not None:
            print(f"report written to {where}")
    if args.json:
        print(json.dumps({"reports": [str(w / "report.json") for _, w in done if w is not None]}))
    if not done:
        print(f"quadflow {args.command}: error: no mission to identify", file=sys.stderr)
        return EXIT_FAILED
    if failed:
        print(f"quadflow {args.command}: error: identification failed in {len(failed)} of {len(done)} mission(s) "
              f"({', '.join(failed)}); see the failures above", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _report_folder(args: argparse.Namespace, default: Path) -> Path:
    """The report folder (``-o`` or ``default``), checked before any work: see quadflow._atomic."""
    from ._atomic import check_report_folder

    out = Path(args.output) if args.output else default
    check_report_folder(out, force=args.force)
    return out


def cmd_identify(args: argparse.Namespace) -> int:
    from .pipeline import load_source

    if (args.source is None) == (args.mission is None):
        print("quadflow identify: error: give either a SOURCE (Flight file or log) or --mission NAME",
              file=sys.stderr)
        return EXIT_USAGE
    stem = Path(args.source).name.replace(".", "_") if args.source else f"cosim_{args.mission}"
    out = _report_folder(args, Path("quadflow-reports") / stem)
    read_options = {k: v for k, v in (("layout", args.layout), ("rate", args.rate)) if v is not None}
    if read_options and args.source is None:
        print("quadflow identify: error: --layout and --rate apply to a log SOURCE, not to --mission",
              file=sys.stderr)
        return EXIT_USAGE
    if args.source is not None:
        flights = load_source(args.source, **read_options)
    else:
        flights = [_cosim_flight(args, args.mission, seed=args.seed)]
    return _identify_and_write(flights, args, out)


def cmd_demo(args: argparse.Namespace) -> int:
    from .pipeline import fly_paper_mission_on_fmu

    out = _report_folder(args, Path("quadflow-demo"))
    foreign = bool(args.fmu or args.mapping or args.params)
    if foreign:  # another FMU or other parameters: Table 1's m and d are no anchors for it
        print(f"flying the paper mission on {args.fmu or 'quadflow FMU'} in closed loop (fmpy co-simulation) ...")
        flight = _cosim_flight(args, "paper", seed=args.seed)
    else:
        print("building quadflow's FMU and flying the paper mission in closed loop (fmpy co-simulation) ...")
        flight = fly_paper_mission_on_fmu(seed=args.seed)
    print(flight)
    if not args.known and not foreign:
        from .pipeline import DEMO_KNOWN

        args.known = dict(DEMO_KNOWN)
        print("anchors: m and d of the paper's Table 1 are given as known (--known overrides), as the paper's EKF "
              "is told; the other methods get them too")
    return _identify_and_write([flight], args, out)


def cmd_batch(args: argparse.Namespace) -> int:
    """``quadflow batch FOLDER -o DIR``: every log under FOLDER -> a report per mission and a summary
    (:func:`quadflow.batch.run_batch`)."""
    from .batch import BatchSettings, run_batch

    src = Path(args.folder).expanduser()
    if not src.exists():  # bad input, not bad usage: exit 1 like any input that cannot be read
        print(f"quadflow batch: error: {src}: no such folder or file", file=sys.stderr)
        return EXIT_FAILED
    configs = args.method_configs
    settings = BatchSettings(methods=tuple(args.methods), known=args.known or {}, configs=configs,
                             convention=args.convention, holdout=args.holdout, figures=not args.no_figures,
                             read_options={k: v for k, v in (("rate", args.rate), ("layout", args.layout))
                                           if v is not None})
    where = f"the Dask cluster at {args.scheduler}" if args.scheduler else (
        "this process" if args.workers == 0 else
        f"{args.workers} local worker process(es)" if args.workers else "local worker processes, one per core")
    if not args.quiet:
        print(f"quadflow batch: {src} -> {args.output} on {where}", file=sys.stderr)
    res = run_batch(src, args.output, settings=settings, workers=args.workers, scheduler=args.scheduler,
                    force=args.force, progress=False if args.quiet else None)
    bad = res.failed
    print(f"{res.n_missions} mission(s) from {res.n_logs} log(s): {len(res.rows) - len(bad)} ok, {len(bad)} not ok"
          f" ({res.n_resumed} resumed from an earlier run) in {res.elapsed_s:.1f} s")
    for r in bad[:50]:
        what = r["source"] + (f" {r['mission']}" if r.get("mission") else "")
        reason = str(r.get("reason", ""))
        print(f"  {what}: {r.get('outcome')}: {reason[:300]}{'...' if len(reason) > 300 else ''}")
    if len(bad) > 50:
        print(f"  ... and {len(bad) - 50} more: see {res.summary_csv}")
    for hint in config_hints([str(r.get("reason", "")) for r in bad]):
        print(f"  {hint}")
    warned = sum(1 for r in res.rows if r.get("warnings"))
    if warned:
        print(f"  {warned} mission(s) with warnings (e.g. a report without figures): see the summary")
    for note in res.notes:
        print(f"note: {note}")
    print(f"summary: {res.summary_html} and {res.summary_csv}")
    if args.json:
        print(json.dumps({"summary_html": str(res.summary_html), "summary_csv": str(res.summary_csv),
                          "missions": res.n_missions, "logs": res.n_logs, "not_ok": len(bad),
                          "resumed": res.n_resumed, "notes": list(res.notes)}))
    if not res.rows:
        print(f"quadflow batch: error: no log found under {src}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK if res.ok else EXIT_FAILED


# ---------------------------------------------------------------------------------------------- parser
def _add_identify_options(p: argparse.ArgumentParser, *, default_output: str | None) -> None:
    p.add_argument("--methods", type=_methods, default="lsq,ekf,pinn",
                   help="comma-separated methods (lsq, ekf, pinn; rotation: the "
                   "rotational estimator on a log's high-rate streams)")
    p.add_argument("--known", type=_known, default={},
                   help="known parameters (anchors), e.g. m=0.65,d=0.165 (default: none for identify; the demo passes "
                        "Table 1's m and d, as the paper's EKF is told)")
    p.add_argument("--gamma", type=_fraction(0.0, 1.0), default=None, help="PINN physics weight in [0, 1]")
    p.add_argument("--pinn", choices=("default", "fast", "paper"), default="default",
                   help="PINN configuration: default (windowed, integrated residual), fast (small budget), "
                   "paper (the paper's one 4x80 tanh network over the record, as a baseline)")
    p.add_argument("--convention", choices=("integral", "paper"), default="integral",
                   help="index convention: true integrals (default) or the paper's sums over samples")
    p.add_argument("--holdout", type=_fraction(0.0, 0.5), default=0.2,
                   help="fraction of the flight held out for the free-run prediction (0..0.5, default 0.2)")
    _add_config_option(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the co-simulation measurement noise")
    p.add_argument("-o", "--output", default=default_output,
                   help="report folder" + ("" if default_output else " (default: quadflow-reports/<source>)")
                   + ": new, empty, or one quadflow made (its quadflow-manifest.json); others are refused")
    p.add_argument("--force", action="store_true", help="write the report into a folder that holds other files "
                   "too: only quadflow's own report files are replaced, the others are left untouched")
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument("--json", action="store_true", help="print the report paths as JSON at the end")


def _add_config_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=_config_item, action="append", default=[], metavar="METHOD.NAME=VALUE",
                   help="set a field of a method's config, e.g. --config ekf.q_vel=0.01 --config "
                   "pinn.time_limit_s=60 (repeatable; values are JSON: numbers, true/false, null, [lists], or a "
                   "plain word; applied on top of --pinn and --gamma; the names are those of EKFConfig, PINNConfig, "
                   "LSQConfig and RotationConfig, listed when one is wrong; recorded in report.json under "
                   "meta.method_settings)")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="quadflow", description="Identify quadrotor dynamics from flight data "
                                     "(PINN, EKF, least squares) - PX4/ArduPilot logs or FMU co-simulation.")
    parser.add_argument("--version", action="version", version=f"quadflow {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="main job: fly the paper mission on quadflow's FMU, identify, report")
    _add_identify_options(p, default_output="quadflow-demo")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("simulate", help="fly a mission in closed-loop co-simulation and save the Flight")
    p.add_argument("--mission", default="paper", help="paper, hover_steps, or a trajectory CSV (t,x,y,z[,psi])")
    p.add_argument("--plant", choices=("fmu", "python"), default="fmu",
                   help="step an FMU with fmpy (default) or the Python model")
    _add_fmu_options(p)
    p.add_argument("--layout", default=None, help="rotor layout preset (plus, px4_quad_x, ardupilot_quad_x, ...; "
                   "default: the FMU's own, plus for the Python model)")
    p.add_argument("--noise", type=_noise, default=None,
                   help="noise sigma per channel, e.g. x=0.05,phi=0.01 (default: paper)")
    p.add_argument("--seed", type=int, default=0, help="seed of the measurement noise")
    p.add_argument("--dt", type=_positive("s"), default=0.01, help="communication step [s]")
    p.add_argument("--duration", type=_positive("s"), default=None, help="flight length [s] (default: the mission's)")
    p.add_argument("-o", "--output", required=True, help="output Flight file (.npz); an existing file is only "
                   "replaced when it is a quadflow Flight file")
    p.add_argument("--force", action="store_true", help="replace an existing output file that is not a Flight file")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("identify", help="identify a Flight file, a log, or a co-simulation run")
    p.add_argument("source", nargs="?", default=None, help="Flight file (.npz) or log (.tlog .bin .log .ulg)")
    p.add_argument("--mission", default=None, help="instead of SOURCE: fly this mission in co-simulation")
    p.add_argument("--plant", choices=("fmu", "python"), default="fmu", help="plant for --mission")
    p.add_argument("--layout", default=None, help="rotor layout of a log's vehicle when its parameters do not say "
                   "(plus, px4_quad_x, ardupilot_quad_x, ardupilot_quad_plus; default: from the log)")
    p.add_argument("--rate", type=_positive("Hz"), default=None,
                   help="log resampling rate [Hz] (default: from the data)")
    _add_identify_options(p, default_output=None)
    _add_fmu_options(p)
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("info", help="what a log holds: messages, rates, airborne segments, references")
    p.add_argument("log", help="flight log (.tlog .bin .log .ulg; the format is told by the content)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("ingest", help="read a log and write each airborne segment as a Flight file")
    p.add_argument("log", help="flight log (.tlog .bin .log .ulg; the format is told by the content)")
    p.add_argument("-o", "--output", default=".", help="output folder (files <log>_seg<N>.flight.npz; an existing "
                   "one is only replaced when it is a quadflow Flight file)")
    p.add_argument("--force", action="store_true", help="replace existing output files that are not Flight files")
    p.add_argument("--rate", type=_positive("Hz"), default=None, help="resampling rate [Hz] (default: from the data)")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("build-fmu", help="build quadflow's quadrotor FMU from its C sources")
    p.add_argument("-o", "--output", default=None, help="output folder (default: build/fmu)")
    p.add_argument("--force", action="store_true", help="rebuild even when up to date, and replace a "
                   "quadflow_quadrotor.fmu there that quadflow did not build")
    p.set_defaults(func=cmd_build_fmu)

    p = sub.add_parser("batch", help="every log under a folder: a report per airborne mission and a fleet summary "
                       "(process pool or Dask cluster)")
    p.add_argument("folder", help="folder searched recursively for logs (.tlog .bin .log .ulg, Flight .npz), "
                   "or one log")
    p.add_argument("-o", "--output", required=True, help="batch output folder: new, empty or an earlier batch's "
                   "(index.html, summary.csv, one folder per log)")
    p.add_argument("--workers", type=_workers, default=None,
                   help="local worker processes (default: the number of cores; 0: run in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask distributed cluster, e.g. tcp://host:8786 (its workers must see "
                   "the same paths)")
    p.add_argument("--force", action="store_true", help="redo missions already done with the same log content "
                   "and settings, and write into a folder holding other files (only quadflow's are replaced)")
    p.add_argument("--methods", type=_methods, default="lsq,ekf,pinn",
                   help="comma-separated methods (lsq, ekf, pinn; rotation: the rotational estimator)")
    p.add_argument("--known", type=_known, default={}, help="known parameters (anchors) for every mission, e.g. "
                   "m=1.2,d=0.25 (default: none)")
    p.add_argument("--gamma", type=_fraction(0.0, 1.0), default=None, help="PINN physics weight in [0, 1]")
    p.add_argument("--pinn", choices=("default", "fast", "paper"), default="default", help="PINN configuration")
    _add_config_option(p)
    p.add_argument("--convention", choices=("integral", "paper"), default="integral", help="index convention")
    p.add_argument("--holdout", type=_fraction(0.0, 0.5), default=0.2,
                   help="fraction of each mission held out for the free-run prediction (default 0.2)")
    p.add_argument("--rate", type=_positive("Hz"), default=None,
                   help="log resampling rate [Hz] (default: from the data)")
    p.add_argument("--layout", default=None, help="rotor layout of every log's vehicle when its parameters do not say "
                   "(a preset name, as for identify)")
    p.add_argument("--no-figures", action="store_true", help="do not draw figures: neither the per-mission figures "
                   "nor the fleet plots of the summary")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary paths and counts as JSON at the end")
    p.set_defaults(func=cmd_batch)
    return parser


def _unrecognized(extra: list[str]) -> str:
    """The one-line error for arguments no option takes, with a hint for the usual cause."""
    from .identify import METHODS

    msg = f"unrecognized argument(s): {' '.join(extra)}"
    words = [w.strip(",") for w in extra]
    if any(w in METHODS for w in words):
        msg += " (--methods takes one comma-separated list without spaces, e.g. --methods lsq,ekf)"
    elif any(w.startswith("-") for w in extra):
        msg += " (an option this command does not have)"
    else:
        msg += " (one SOURCE or folder per command; quote a path that holds spaces)"
    return msg


RUN_GC_THRESHOLDS = (700, 10, 100)
"""The garbage collector's thresholds for one ``quadflow`` command run as a program (``gc.set_threshold``):
CPython's defaults but full collections ten times rarer. A command imports a few hundred thousand long-lived
objects (numpy, scipy, pandas, numba, matplotlib) and makes little cyclic garbage; with the defaults the full
collections during those imports rescan all of them, about 0.5 s of a least-squares run that find next to nothing.
Young collections run as before; a long run (EKF noise search, PINN training) still gets full collections."""


def _program_gc(start: bool) -> None:
    """Garbage-collector settings of a command run as a program (:func:`main` without ``argv``): at the start
    :data:`RUN_GC_THRESHOLDS`; at the end, everything alive is frozen (``gc.freeze``), so the interpreter's exit
    does not scan the whole heap once more just before the process ends (about 0.3-0.6 s; atexit handlers, stream
    flushes and module cleanup run as always)."""
    import gc

    if start:
        gc.set_threshold(*RUN_GC_THRESHOLDS)
    else:
        gc.freeze()


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``quadflow`` command; ``argv`` None: the program's own command line (the ``quadflow`` script and
    ``python -m quadflow``, which exit right after, so the collector is set for one short process:
    :func:`_program_gc`). Returns the exit status (:class:`ExitCode`)."""
    if argv is not None:
        return _main(argv)
    _program_gc(True)
    try:
        return _main(None)
    finally:
        _program_gc(False)


def _main(argv: Sequence[str] | None) -> int:
    import os

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        prog = f"quadflow {args.command}" if getattr(args, "command", None) else "quadflow"
        print(f"{prog}: error: {_unrecognized(extra)} (see: {prog} --help)", file=sys.stderr)
        sys.exit(EXIT_USAGE)  # as argparse's own usage errors
    try:
        if hasattr(args, "methods"):
            args.method_configs = _method_configs(args)
        return int(args.func(args))
    except UsageError as e:
        print(f"quadflow {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OutputRefused as e:  # the override is the command-line flag here, not the library's force=True
        print(f"quadflow {args.command}: error: {e.message_for(cli=True)}", file=sys.stderr)
        return ExitCode.FAILED
    except QuadflowError as e:
        print(f"quadflow {args.command}: error: {e}", file=sys.stderr)
        return ExitCode.FAILED
    except OSError as e:  # a file system problem outside quadflow's own writers
        where = f"{e.filename}: " if e.filename else ""
        print(f"quadflow {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED
    except Exception as e:  # a bug: one line, not a traceback, unless asked for
        if os.environ.get("QUADFLOW_TRACEBACK"):
            raise
        from .pipeline import internal_error_text

        print(f"quadflow {args.command}: error: {internal_error_text(e)}; QUADFLOW_TRACEBACK=1 shows the traceback",
              file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
