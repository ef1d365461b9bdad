"""Cases for the log-path benchmark: a simulated flight written to a log file, read back, scored against the truth.

This module is the shared harness of ``bench_log_path.py`` (and of quick checks while developing an identifier).
The identifiers only ever see what the reader gives them (``quadflow.pipeline.load_source``); the truth of the
simulation stays here and is used only by :func:`score`.

Formats:

- ``tlog``: quadflow's own MAVLink writer (:func:`quadflow.writers.write_tlog`, ArduPilot);
- ``tlog-pymavlink``: a tlog encoded here with pymavlink's MAVLink encoder directly (HEARTBEAT, PARAM_VALUE,
  ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW), PWM computed here from ArduPilot's documented output
  mapping, so that a mistake shared by quadflow's writer and reader cannot hide;
- ``bin``: quadflow's DataFlash writer; ``ulg``: quadflow's ULog writer (PX4 quad X).

Velocity modes: ``noisy`` (every state channel carries white noise: 0.05 m, 0.05 m/s, 0.01 rad, 0.01 rad/s) and
``smooth`` (velocities written noise-free, as an autopilot's smooth estimate).
"""

from __future__ import annotations

import math
import os
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from quadflow.flight import Flight  # noqa: E402
from quadflow.model import STATE_NAMES  # noqa: E402
from quadflow.params import ARDUPILOT_QUAD_X, GROUP_NAMES, PARAM_NAMES, PLUS_PAPER, PX4_QUAD_X, TABLE1, QuadParams  # noqa: E402

FORMATS = ("tlog", "tlog-pymavlink", "bin", "ulg")
NOISY = {"x": 0.05, "y": 0.05, "z": 0.05, "vx": 0.05, "vy": 0.05, "vz": 0.05,
         "phi": 0.01, "theta": 0.01, "psi": 0.01, "w1": 0.01, "w2": 0.01, "w3": 0.01}
SMOOTH_VEL = {k: v for k, v in NOISY.items() if k not in ("vx", "vy", "vz")}
BOOT_S = 10.0


def random_vehicle(rng: np.random.Generator) -> QuadParams:
    """A plausible quadrotor: m 0.3-2 kg, arm 0.1-0.3 m, thrust-to-weight 1.6-3, J ~ m d^2, k from b."""
    m = float(rng.uniform(0.3, 2.0))
    d = float(rng.uniform(0.1, 0.3))
    tw = float(rng.uniform(1.6, 3.0))
    b = tw * m * 9.81 / 4.0
    jx = m * d * d * float(rng.uniform(1.0, 2.0))
    jy = jx * float(rng.uniform(0.8, 1.25))
    jz = (jx + jy) * float(rng.uniform(0.65, 0.95))
    k = b * float(rng.uniform(0.01, 0.03))
    return QuadParams(m=m, d=d, Jx=jx, Jy=jy, Jz=jz, b=b, k=k)


@dataclass
class Case:
    """One simulated flight written as a log: where the log is and the truth kept aside for scoring."""

    name: str
    path: Path
    truth: QuadParams
    truth_flight: Flight  # the simulation itself (truth states at t_k), never given to an identifier
    fmt: str
    velocities: str
    saturation: float  # fraction of samples with a command at 0 or 1
    boot_s: float = BOOT_S


DITHER_RMS = 0.003
"""RMS per rotor (command units) of the multisine dither that makes each seed's flight distinct (``flights=
"distinct"``): 0.3 % of full command, 0.5-8 Hz, phases from the seed. Without it every noise seed flies
bit-identical commands (the controller flies the truth), so all seeds share one PWM-rounding error and a
coverage count over seeds cannot see that error."""


def fly_case(seed: int, *, vehicle: str = "paper", velocities: str = "noisy", layout: Any = None,
             flights: str = "distinct") -> tuple[Flight, QuadParams]:
    """Fly the paper mission for noise seed ``seed`` on the Table 1 vehicle (``vehicle="paper"``) or on random
    plausible vehicle ``seed`` (``vehicle="random"``). ``flights="distinct"`` (default) adds a small per-seed
    dither (:data:`DITHER_RMS`) so that every seed is its own flight; ``"same"`` flies the paper scenario
    exactly, the seeds differing only in measurement noise."""
    from quadflow.control import Excitation
    from quadflow.sources.cosim import fly

    if flights not in ("distinct", "same"):
        raise ValueError(f"flights must be 'distinct' or 'same', got {flights!r}")
    exc = (Excitation(kind="multisine", amplitude=DITHER_RMS, f_min=0.5, f_max=8.0, n_freqs=12, t_start=2.0,
                      seed=10_000 + seed) if flights == "distinct" else None)

    params = TABLE1 if vehicle == "paper" else random_vehicle(np.random.default_rng(1000 + seed))
    lay = layout if layout is not None else (PLUS_PAPER if vehicle == "paper" else ARDUPILOT_QUAD_X)
    noise = NOISY if velocities == "noisy" else SMOOTH_VEL
    flight = fly("paper", params=params, layout=lay, noise=noise, seed=seed, excitation=exc)
    return flight, params


def write_case(flight: Flight, params: QuadParams, fmt: str, folder: Path, name: str, velocities: str) -> Case:
    """Write ``flight`` (its measured channels) as a log of format ``fmt`` in ``folder``."""
    from quadflow import writers

    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "tlog":
        path = writers.write_tlog(flight, folder / f"{name}.tlog", values="measured",
                                  remap_motors=flight.meta.layout.name == PLUS_PAPER.name, boot_time_s=BOOT_S)
    elif fmt == "bin":
        path = writers.write_dataflash(flight, folder / f"{name}.bin", values="measured",
                                       remap_motors=flight.meta.layout.name == PLUS_PAPER.name, boot_time_s=BOOT_S)
    elif fmt == "ulg":
        path = writers.write_ulog(flight, folder / f"{name}.ulg", values="measured", boot_time_s=BOOT_S)
    elif fmt == "tlog-pymavlink":
        path = write_tlog_pymavlink(flight, params, folder / f"{name}-pmv.tlog")
    else:
        raise ValueError(f"unknown format {fmt!r}; choose from {FORMATS}")
    U = flight.U
    sat = float(np.mean(np.any((U <= 1e-9) | (U >= 1 - 1e-9), axis=1)))
    return Case(name=name, path=Path(path), truth=params, truth_flight=flight, fmt=fmt, velocities=velocities,
                saturation=sat)


def make_case(seed: int, fmt: str, folder: Path, *, vehicle: str = "paper", velocities: str = "noisy",
              flights: str = "distinct") -> Case:
    """Fly, then write one log (the ULog and pymavlink cases fly a quad X; the others the vehicle's layout)."""
    layout = None
    if fmt == "ulg":
        layout = PX4_QUAD_X
    elif fmt == "tlog-pymavlink":
        layout = ARDUPILOT_QUAD_X
    flight, params = fly_case(seed, vehicle=vehicle, velocities=velocities, layout=layout, flights=flights)
    return write_case(flight, params, fmt, folder, f"{vehicle}-s{seed}-{velocities}-{fmt.replace('-', '_')}",
                      velocities)


# ------------------------------------------------------------------------------------------ pymavlink tlog
def write_tlog_pymavlink(flight: Flight, params: QuadParams, path: Path) -> Path:
    """An ArduCopter quad-X tlog encoded with pymavlink's own MAVLink encoder (not quadflow's writer).

    Frames converted here (z-up/FLU -> NED/FRD: y, z, theta, psi, q, r negated), PWM from ArduPilot's output
    mapping with MOT_THST_EXPO = 1 (thrust = a^2, so the throttle fraction a is the paper's u):
    ``PWM = MIN + (MAX - MIN) (SPIN_MIN + (SPIN_MAX - SPIN_MIN) u)``.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mav

    if flight.meta.layout.name != ARDUPILOT_QUAD_X.name:
        raise ValueError("write_tlog_pymavlink writes ArduPilot quad X only")
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    pmin, pmax, smin, smax = 1000.0, 2000.0, 0.15, 0.95
    hover = (params.m * 9.81 / (4 * params.b))
    prm = {"FRAME_CLASS": 1, "FRAME_TYPE": 1, "MOT_PWM_MIN": pmin, "MOT_PWM_MAX": pmax, "MOT_SPIN_ARM": 0.1,
           "MOT_SPIN_MIN": smin, "MOT_SPIN_MAX": smax, "MOT_THST_EXPO": 1.0, "MOT_BAT_VOLT_MAX": 0.0,
           "MOT_BAT_VOLT_MIN": 0.0, "MOT_THST_HOVER": hover, "SERVO1_FUNCTION": 33, "SERVO2_FUNCTION": 34,
           "SERVO3_FUNCTION": 35, "SERVO4_FUNCTION": 36}
    meas = flight.measurements
    cols = []
    for c in STATE_NAMES:
        cols.append(meas[c].to_numpy() if c in meas.columns else flight.states[c].to_numpy())
    S = np.column_stack(cols)
    sign = np.array([1, -1, -1, 1, -1, -1, 1, -1, -1, 1, -1, -1], dtype=float)
    S = S * sign
    yaw = (S[:, 8] + math.pi) % (2 * math.pi) - math.pi
    pwm = np.rint(pmin + (pmax - pmin) * (smin + (smax - smin) * flight.U)).astype(int)
    epoch = 1767225600.0
    out = bytearray()

    def rec(t_boot: float, msg: Any) -> None:
        out.extend(struct.pack(">Q", int(round((epoch + t_boot) * 1e6))))
        out.extend(msg.pack(enc))

    t = flight.t - flight.t[0] + BOOT_S
    armed = mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
    rec(t[0] - 1.0, mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, armed, 4,
                                                  mav.MAV_STATE_ACTIVE, 3))
    for i, (k, v) in enumerate(prm.items()):
        rec(t[0] - 0.9, mav.MAVLink_param_value_message(k.encode(), float(v), mav.MAV_PARAM_TYPE_REAL32, len(prm), i))
    next_hb = t[0]
    for i in range(flight.n):
        if t[i] >= next_hb - 1e-9 or i == flight.n - 1:
            rec(t[i], mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, armed, 4,
                                                    mav.MAV_STATE_ACTIVE, 3))
            rec(t[i], mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_IN_AIR))
            next_hb += 1.0
        ms = int(round(t[i] * 1000))
        rec(t[i], mav.MAVLink_attitude_message(ms, S[i, 6], S[i, 7], yaw[i], S[i, 9], S[i, 10], S[i, 11]))
        rec(t[i], mav.MAVLink_local_position_ned_message(ms, S[i, 0], S[i, 1], S[i, 2], S[i, 3], S[i, 4], S[i, 5]))
        p = pwm[i]
        rec(t[i], mav.MAVLink_servo_output_raw_message(int(round(t[i] * 1e6)) & 0xFFFFFFFF, 0, int(p[0]), int(p[1]),
                                                       int(p[2]), int(p[3]), 0, 0, 0, 0))
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(bytes(out))
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------------------ scoring
@dataclass
class Score:
    method: str
    status: str
    groups: dict[str, dict[str, Any]] = field(default_factory=dict)
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    state_mae: dict[str, float] = field(default_factory=dict)
    elapsed_s: float = 0.0
    noise: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "status": self.status, "groups": self.groups, "params": self.params,
                "state_mae": self.state_mae, "elapsed_s": self.elapsed_s, "noise": self.noise}


def _entry(est: Any, truth: float) -> dict[str, Any]:
    v = getattr(est, "value", None)
    sd = getattr(est, "std", None)
    rel = None if v is None else (v - truth) / truth
    z = None if (v is None or not sd) else (v - truth) / sd
    return {"value": v, "std": sd, "truth": truth, "rel": rel, "z": z, "status": str(getattr(est, "status", ""))}


def score(result: Any, case: Case, read_flight: Flight) -> Score:
    """Errors of ``result`` against the case's truth: groups and determined parameters (value, std, rel, z) and the
    reconstructed-state MAE against the true states (positions [m], angles [rad]) at the result's times."""
    tg = case.truth.groups()
    sc = Score(method=result.method, status=str(result.status), elapsed_s=float(result.elapsed_s),
               noise={k: float(v) for k, v in read_flight.meta.noise.items()})
    for i, g in enumerate(GROUP_NAMES):
        e = result.groups.get(g)
        raw_v = float(result.theta[i]) if result.theta is not None and np.isfinite(result.theta[i]) else None
        sd = None
        if result.theta_cov is not None and np.isfinite(result.theta_cov[i, i]):
            sd = float(math.sqrt(max(result.theta_cov[i, i], 0.0)))
        d = {"value": raw_v, "std": sd, "truth": float(tg[i]),
             "rel": None if raw_v is None else (raw_v - tg[i]) / tg[i],
             "z": None if (raw_v is None or not sd) else (raw_v - tg[i]) / sd,
             "status": str(getattr(e, "status", ""))}
        sc.groups[g] = d
    for p in PARAM_NAMES:
        e = result.params.get(p)
        if e is None or e.value is None or str(e.status).endswith("known") or "known" == str(e.status):
            continue
        sc.params[p] = _entry(e, float(getattr(case.truth, p)))
    st = result.states
    if st is not None and len(st) and getattr(result, "states_kind", "reconstruction") == "reconstruction":
        # log time of the read flight's sample t: meta.segment[0] + t; the simulation's: t_sim + boot
        t_log = read_flight.meta.segment[0] + st["t"].to_numpy()
        t_sim = t_log - case.boot_s
        truth_S = case.truth_flight.S
        ts = case.truth_flight.t
        ok = (t_sim >= ts[0]) & (t_sim <= ts[-1])
        if ok.sum() > 10:
            pos = np.column_stack([np.interp(t_sim[ok], ts, truth_S[:, j]) for j in range(3)])
            ang = np.column_stack([np.interp(t_sim[ok], ts, truth_S[:, j]) for j in (6, 7, 8)])
            P = st[["x", "y", "z"]].to_numpy()[ok]
            A = st[["phi", "theta", "psi"]].to_numpy()[ok]
            dA = np.angle(np.exp(1j * (A - ang)))
            sc.state_mae = {"position_m": float(np.mean(np.abs(P - pos))), "angle_rad": float(np.mean(np.abs(dA)))}
    return sc


def run_case(case: Case, methods: tuple[str, ...], known: dict[str, float] | None, configs: dict[str, Any] | None = None
             ) -> tuple[list[Score], Flight]:
    """Read the case's log as a user would (``load_source``) and fit each method (no truth passed)."""
    from quadflow.identify import fit
    from quadflow.pipeline import load_source

    flights = load_source(case.path)
    if len(flights) != 1:
        raise RuntimeError(f"{case.path}: expected one airborne segment, got {len(flights)}")
    fl = flights[0]
    out = []
    for m in methods:
        t0 = time.perf_counter()
        r = fit(fl, m, known=known, config=(configs or {}).get(m))
        s = score(r, case, fl)
        s.elapsed_s = time.perf_counter() - t0
        out.append(s)
    return out, fl


def rms(xs: list[float]) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(math.sqrt(np.mean(np.square(xs)))) if xs else float("nan")
