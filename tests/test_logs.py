"""Log readers: frames, thrust curves, the six real logs against SOURCES.md, and bad input.

Tolerances are stated next to each check with where they come from.
"""

from __future__ import annotations

import math
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from quadflow.errors import LogReadError
from quadflow.flight import Flight
from quadflow.frames import euler_ned_to_zup, rotation_zyx, vec_ned_to_zup
from quadflow.sources.logs import detect_kind, format_info, ingest, inspect_log, read_log
from quadflow.sources.rawlog import ThrustCurve, quat_to_euler_zyx, unwrap_angle

LOGS = Path(__file__).resolve().parents[2] / "shared" / "logs"

# SOURCES.md figures: kind, airborne [s], motor-output rate [Hz], attitude rate [Hz], segments
REAL = {
    "log171.bin": ("dataflash_bin", 169.0, 50.0, 9.9),
    "16.BIN": ("dataflash_bin", 136.0, 10.0, 50.0),
    "dataflash-sample-1.bin": ("dataflash_bin", 261.0, 10.0, 10.0),
    "2018-09-25 15-36-53.tlog": ("tlog", 371.0, 1.3, 1.9),
    "mav.tlog": ("tlog", 22.5, 4.0, 4.0),
    "esc_status_log.ulg": ("ulog", 38.9, 10.0, 31.0),
}


def _need(name: str) -> Path:
    p = LOGS / name
    if not p.is_file():
        pytest.skip(f"shared log {p} not present")
    return p


_CACHE: dict[str, tuple] = {}


def _read(name: str) -> tuple:
    if name not in _CACHE:
        p = _need(name)
        _CACHE[name] = (inspect_log(p), read_log(p))
    return _CACHE[name]


# ---------------------------------------------------------------------------------------------------- frames
def test_flip_maps_zyx_rotation(rng: np.random.Generator) -> None:
    t = np.diag([1.0, -1.0, -1.0])
    for _ in range(50):
        phi, theta, psi = rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), rng.uniform(-math.pi, math.pi)
        lhs = t @ rotation_zyx(phi, theta, psi) @ t
        e = euler_ned_to_zup(np.array([phi, theta, psi]))
        np.testing.assert_allclose(lhs, rotation_zyx(*e), atol=1e-12)


def test_rotation_third_column_is_model_thrust_direction(rng: np.random.Generator) -> None:
    """Ties the frame tests to the model's R: QuadModel.f's acceleration + g e3 is R[:, 2] (b/m) sum(u^2)
    (exact up to rounding: rtol 1e-12, atol 1e-12 m/s^2), and the vectorised call equals the scalar one."""
    from quadflow.model import QuadModel
    from quadflow.params import TABLE1

    model, theta = QuadModel(), TABLE1.groups()
    angles = np.column_stack([rng.uniform(-math.pi, math.pi, 50), rng.uniform(-1.5, 1.5, 50),
                              rng.uniform(-math.pi, math.pi, 50)])
    R_all = rotation_zyx(angles[:, 0], angles[:, 1], angles[:, 2])
    assert R_all.shape == (50, 3, 3)
    for k, (phi, theta_, psi) in enumerate(angles):
        s = rng.normal(size=12)
        s[6:9] = phi, theta_, psi
        u = rng.uniform(0.2, 1.0, 4)
        acc = model.f(0.0, s, u, theta)[3:6] + np.array([0.0, 0.0, model.gravity])
        R = rotation_zyx(phi, theta_, psi)
        np.testing.assert_allclose(acc, R[:, 2] * theta[0] * np.sum(u * u), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(R_all[k], R, rtol=0, atol=1e-15)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_vectors_and_rates_flip() -> None:
    np.testing.assert_array_equal(vec_ned_to_zup(np.array([[1.0, 2.0, 3.0]])), [[1.0, -2.0, -3.0]])


def test_quaternion_to_euler_known_cases(rng: np.random.Generator) -> None:
    # 90 deg yaw about z
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(quat_to_euler_zyx(q), [0.0, 0.0, math.pi / 2], atol=1e-12)
    # composed q = qz(psi) qy(theta) qx(phi): rotation matrix of the Euler result equals the quaternion's
    for _ in range(20):
        phi, theta, psi = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        qx = np.array([math.cos(phi / 2), math.sin(phi / 2), 0, 0])
        qy = np.array([math.cos(theta / 2), 0, math.sin(theta / 2), 0])
        qz = np.array([math.cos(psi / 2), 0, 0, math.sin(psi / 2)])
        q = _qmul(_qmul(qz, qy), qx) * 3.0  # not unit: the function normalises
        np.testing.assert_allclose(quat_to_euler_zyx(q), [phi, theta, psi], atol=1e-9)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def test_unwrap_removes_jumps() -> None:
    a = np.array([3.0, 3.1, -3.1, -3.0])
    u = unwrap_angle(a)
    assert np.all(np.abs(np.diff(u)) < 0.3)


# ---------------------------------------------------------------------------------------------------- thrust
def test_ardupilot_thrust_curve_values() -> None:
    tc = ThrustCurve(kind="ardupilot", out_min=1000, out_max=2000, spin_min=0.15, spin_max=0.95, expo=0.5)
    # PWM 1550: p = 0.55, a = (0.55 - 0.15)/0.8 = 0.5, T = 0.5*0.5 + 0.5*0.25 = 0.375, u = sqrt(T)
    assert tc.throttle(np.array([1550.0]))[0] == pytest.approx(0.5, abs=1e-12)
    assert tc.thrust(np.array([1550.0]))[0] == pytest.approx(0.375, abs=1e-12)
    assert tc.command(np.array([1550.0]))[0] == pytest.approx(math.sqrt(0.375), abs=1e-12)
    # below spin_min and above spin_max clip
    np.testing.assert_allclose(tc.command(np.array([1000.0, 2000.0])), [0.0, 1.0])
    # battery compensation undone: the same thrust at half the throttle with ratio 0.5? a' = a r
    tcb = ThrustCurve(kind="ardupilot", spin_min=0.0, spin_max=1.0, expo=0.0, battery_compensation=True)
    assert tcb.thrust(np.array([1800.0]), 0.5)[0] == pytest.approx(0.4, abs=1e-12)


def test_px4_uavcan_scale() -> None:
    tc = ThrustCurve(kind="px4_uavcan", out_min=0.0, out_max=8191.0, expo=0.0)
    assert tc.thrust(np.array([4095.5]))[0] == pytest.approx(0.5, abs=1e-12)


# ---------------------------------------------------------------------------------------------------- synthetic
_TXT_FMT = """FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns
FMT, 129, 23, PARM, QNf, TimeUS,Name,Value
FMT, 130, 40, ATT, QffffffHH, TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw
FMT, 131, 40, RATE, Qffffffffffff, TimeUS,RDes,R,ROut,PDes,P,POut,YDes,Y,YOut,ADes,A,AOut
FMT, 132, 40, RCOU, QHHHHHHHHHHHHHH, TimeUS,C1,C2,C3,C4,C5,C6,C7,C8,C9,C10,C11,C12,C13,C14
FMT, 133, 40, XKF1, QffffffffffffffB, TimeUS,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH,C
FMT, 134, 5, EV, QB, TimeUS,Id
FMT, 135, 60, MSG, QZ, TimeUS,Message
"""
_PARAMS = {"FRAME_CLASS": 1, "FRAME_TYPE": 1, "MOT_PWM_MIN": 1000, "MOT_PWM_MAX": 2000, "MOT_SPIN_MIN": 0.15,
           "MOT_SPIN_MAX": 0.95, "MOT_THST_EXPO": 0.5, "MOT_BAT_VOLT_MAX": 0, "MOT_THST_HOVER": 0.375}


def _text_log(path: Path, *, duration: float = 20.0, rate: float = 10.0, motors: bool = True,
              gap: tuple[float, float] | None = None, firmware: str = "ArduCopter V4.0.0 (test)",
              params: dict[str, float] | None = None) -> Path:
    lines = [_TXT_FMT.strip()]
    lines += [f"PARM, 1000, {k}, {v}" for k, v in {**_PARAMS, **(params or {})}.items()]
    lines.append(f"MSG, 1000, {firmware}")
    lines.append("EV, 1500000, 10")
    n = int(duration * rate)
    for k in range(n):
        t = 2.0 + k / rate
        tu = int(round(t * 1e6))
        if gap is None or not (gap[0] <= t - 2.0 < gap[1]):
            # NED/FRD: roll 10 deg, pitch 5 deg, yaw 350 deg; rates (deg/s) 1, 2, 3; PN 1, PE 2, PD -3
            lines.append(f"ATT, {tu}, 0, 10.0, 0, 5.0, 0, 350.0, 0, 0")
            lines.append(f"RATE, {tu}, 0, 1.0, 0, 0, 2.0, 0, 0, 3.0, 0, 0, 0, 0")
            lines.append(f"XKF1, {tu}, 10, 5, 350, 0.1, 0.2, 0.3, 0, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0")
        if motors:
            lines.append(f"RCOU, {tu}, 1550, 1550, 1550, 1550, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0")
    lines.append(f"EV, {int((2.0 + duration) * 1e6)}, 11")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_text_log_conversions_end_to_end(tmp_path: Path) -> None:
    p = _text_log(tmp_path / "synthetic.log")
    assert detect_kind(p) == "dataflash_log"
    (f,) = read_log(p)
    s = f.states
    d = math.pi / 180
    # frames: (x, -y, -z), (p, -q, -r), (phi, -theta, -psi); yaw 350 deg -> psi = -350 deg == +10 deg mod 360
    np.testing.assert_allclose(s[["x", "y", "z"]].to_numpy()[0], [1.0, -2.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(s[["vx", "vy", "vz"]].to_numpy()[0], [0.1, -0.2, -0.3], atol=1e-6)
    np.testing.assert_allclose(s[["w1", "w2", "w3"]].to_numpy()[0], [1 * d, -2 * d, -3 * d], atol=1e-9)
    np.testing.assert_allclose(s[["phi", "theta"]].to_numpy()[0], [10 * d, -5 * d], atol=1e-7)
    assert math.remainder(s["psi"].to_numpy()[0] - 10 * d, 2 * math.pi) == pytest.approx(0.0, abs=1e-7)
    # command: PWM 1550 with expo 0.5 -> u = sqrt(0.375)
    np.testing.assert_allclose(f.U, math.sqrt(0.375), atol=1e-12)
    assert f.meta.source_kind == "dataflash_log" and f.meta.layout.name == "ardupilot_quad_x"
    assert f.meta.sample_rate == 10.0 and f.meta.state_source == "autopilot_estimate"
    assert f.meta.references["MOT_THST_HOVER"] == pytest.approx(0.375)
    assert f.meta.extra["hover"]["thrust_fraction_mean"] == pytest.approx(0.375, abs=1e-9)
    assert f.meta.gaps == ()


def test_gap_is_recorded_not_bridged(tmp_path: Path) -> None:
    # 1.5 s without attitude at 10 Hz: > 5 periods -> a gap, < split_gap (2 s) -> kept in one segment
    p = _text_log(tmp_path / "gap.log", gap=(8.0, 9.5))
    (f,) = read_log(p)
    assert f.meta.gaps, "the attitude gap must be listed"
    g0, g1 = f.meta.gaps[0]
    assert g0 == pytest.approx(7.9, abs=0.11) and g1 == pytest.approx(9.5, abs=0.11)
    assert any("gap in states" in n for n in f.meta.notes)
    # 4 s without attitude (> split_gap) splits the segment
    p2 = _text_log(tmp_path / "gap2.log", gap=(8.0, 12.0))
    fl = read_log(p2)
    assert len(fl) == 2


def test_log_without_motor_outputs(tmp_path: Path) -> None:
    p = _text_log(tmp_path / "nomotors.log", motors=False)
    with pytest.raises(LogReadError) as ei:
        read_log(p)
    msg = str(ei.value)
    assert "nomotors.log" in msg and "no motor outputs" in msg and "RCOU" in msg and "ATT" in msg
    info = inspect_log(p)
    assert any("no motor outputs" in pr for pr in info.problems)


def _tlog(path: Path, mav_type: int, autopilot: int = 3, n: int = 60,
          params: tuple[tuple[str, float, int], ...] = ()) -> Path:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    class _Buf:
        def __init__(self) -> None:
            self.data = b""

        def write(self, b: bytes) -> None:
            self.data += b

    out = bytearray()
    m = mav.MAVLink(_Buf(), srcSystem=1, srcComponent=1)
    for k in range(n):
        tb = 1000 + 100 * k
        msgs = [m.attitude_encode(tb, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0),
                m.servo_output_raw_encode(tb * 1000, 0, 1600, 1600, 1600, 1600, 0, 0, 0, 0)]
        if k % 10 == 0:
            msgs.insert(0, m.heartbeat_encode(mav_type, autopilot, 128 | 1, 0, 4))
        if k == 1:
            for i, (name, value, ptype) in enumerate(params):
                if ptype == 6:  # PX4: int32 bit-cast into the float field
                    value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
                msgs.append(m.param_value_encode(name.encode(), value, ptype, len(params), i))
        for msg in msgs:
            out += struct.pack(">Q", 1_700_000_000_000_000 + tb * 1000) + msg.pack(m)
    path.write_bytes(bytes(out))
    return path


def test_fixed_wing_tlog_is_refused(tmp_path: Path) -> None:
    p = _tlog(tmp_path / "plane.tlog", mav_type=1)
    assert detect_kind(p) == "tlog"
    with pytest.raises(LogReadError) as ei:
        read_log(p)
    msg = str(ei.value)
    assert "plane.tlog" in msg and "fixed_wing" in msg and "not a quadrotor" in msg
    assert any("fixed_wing" in pr for pr in inspect_log(p).problems)


@pytest.mark.parametrize("firmware,params,found", [
    ("ArduPlane V4.0.0 (test)", {}, "fixed_wing"),
    ("ArduCopter V4.0.0 (test)", {"FRAME_CLASS": 2}, "hexa"),
])
def test_non_quad_dataflash_is_refused(tmp_path: Path, firmware: str, params: dict, found: str) -> None:
    p = _text_log(tmp_path / "other.log", firmware=firmware, params=params)
    with pytest.raises(LogReadError, match=f"not a quadrotor.*{found}"):
        read_log(p)


def test_quad_tlog_synthetic_reads(tmp_path: Path) -> None:
    (f,) = read_log(_tlog(tmp_path / "quad.tlog", mav_type=2))
    assert f.meta.source_kind == "tlog" and f.duration == pytest.approx(5.9, abs=0.11)
    assert f.states["phi"].to_numpy()[0] == pytest.approx(0.1, abs=1e-6)


def test_tlog_reboot_keeps_boots_apart(tmp_path: Path) -> None:
    a = _tlog(tmp_path / "a.tlog", mav_type=2).read_bytes()
    p = tmp_path / "reboot.tlog"
    p.write_bytes(a + a)  # the second boot's clock restarts at 1 s
    fl = read_log(p)
    assert len(fl) == 2 and all(f.duration == pytest.approx(5.9, abs=0.11) for f in fl)
    assert fl[1].meta.segment[0] > fl[0].meta.segment[1]
    assert any("boot clock restarted 1 time" in n for n in fl[0].meta.notes)


def test_px4_tlog_integer_params_decoded(tmp_path: Path) -> None:
    prm = (("SYS_AUTOSTART", 4001, 6), ("CA_ROTOR_COUNT", 4, 6), ("PWM_MAIN_MIN", 1000, 6),
           ("PWM_MAIN_MAX", 2000, 6), ("THR_MDL_FAC", 1.0, 9), ("MPC_THR_HOVER", 0.36, 9))
    (f,) = read_log(_tlog(tmp_path / "px4.tlog", mav_type=2, autopilot=12, params=prm))
    assert f.meta.layout.name == "px4_quad_x" and "SYS_AUTOSTART=4001" in f.meta.vehicle
    # PWM 1600 -> s = 0.6, THR_MDL_FAC = 1: T = s^2 -> u = sqrt(T) = 0.6
    np.testing.assert_allclose(f.U, 0.6, atol=1e-12)
    assert f.meta.references["MPC_THR_HOVER"] == pytest.approx(0.36)


# ---------------------------------------------------------------------------------------------------- bad input
def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "empty.bin"
    p.write_bytes(b"")
    with pytest.raises(LogReadError, match="empty"):
        read_log(p)


def test_random_bytes(tmp_path: Path, rng: np.random.Generator) -> None:
    p = tmp_path / "noise.tlog"
    p.write_bytes(rng.integers(0, 256, 20000, dtype=np.uint8).tobytes())
    with pytest.raises(LogReadError, match="unknown log format") as ei:
        read_log(p)
    assert "noise.tlog" in str(ei.value) and "ULog" in str(ei.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(LogReadError, match="no such file"):
        inspect_log(tmp_path / "nope.ulg")


def test_wrong_extension_reads_by_content(tmp_path: Path) -> None:
    src = _need("log171.bin")
    p = tmp_path / "renamed.ulg"
    shutil.copyfile(src, p)
    assert detect_kind(p) == "dataflash_bin"
    fl = read_log(p)
    assert len(fl) == len(_read("log171.bin")[1])


def test_leading_garbage_before_dataflash(tmp_path: Path, rng: np.random.Generator) -> None:
    src = _need("16.BIN")
    p = tmp_path / "junk_first.bin"
    p.write_bytes(rng.integers(0, 256, 700, dtype=np.uint8).tobytes() + src.read_bytes())
    assert detect_kind(p) == "dataflash_bin"
    fl = read_log(p)
    assert len(fl) == 1 and fl[0].duration == pytest.approx(_read("16.BIN")[1][0].duration, abs=0.05)
    assert any("700 byte(s) before the first valid record skipped" in n for n in fl[0].meta.notes)


def test_truncated_log_keeps_what_is_there(tmp_path: Path) -> None:
    src = _need("log171.bin")
    data = src.read_bytes()
    p = tmp_path / "half.bin"
    p.write_bytes(data[: len(data) // 2])
    fl = read_log(p)  # airborne from ~83 s of a 243 s log: half the file still holds part of the flight
    full = _read("log171.bin")[1]
    assert 0 < sum(f.duration for f in fl) < sum(f.duration for f in full)


def test_bad_options(tmp_path: Path) -> None:
    from quadflow.errors import ConfigError

    p = _text_log(tmp_path / "ok.log")
    with pytest.raises(ConfigError):
        read_log(p, rate=-1)
    with pytest.raises(ConfigError):
        read_log(p, layout="hexa")
    with pytest.raises(ConfigError):
        read_log(p, thrust_curve={"bogus": 1})
    (f,) = read_log(p, thrust_curve="pwm", rate=20.0)
    np.testing.assert_allclose(f.U, 0.5, atol=1e-12)  # u = throttle fraction a
    assert f.meta.sample_rate == 20.0


# ---------------------------------------------------------------------------------------------------- real logs
@pytest.mark.parametrize("name", list(REAL))
def test_real_log_figures(name: str) -> None:
    kind, airborne, r_mot, r_att = REAL[name]
    info, flights = _read(name)
    assert detect_kind(LOGS / name) == kind
    assert info.vehicle_type == "quadrotor" and info.layout in ("ardupilot_quad_x", "px4_quad_x")
    assert flights and all(isinstance(f, Flight) for f in flights)
    total = sum(s[2] for s in info.segments)
    # SOURCES.md measures airborne with a motor threshold (mean output above 35 % of the PWM range) or the PX4
    # land detector; quadflow finds take-off and landing from the motion and the thrust: within 2 s in total.
    # The exception is explained and measured in test_airborne_vs_sources_threshold: SOURCES.md's 371 s for the
    # 2018 tlog include a 6 s run above its threshold that is mostly on the ground and is no 5 s flight.
    expected = airborne - _short_threshold_runs(name) if name.endswith(".tlog") else airborne
    assert abs(total - expected) <= 2.0, (total, airborne, expected)
    # median rates within 15 % of SOURCES.md (which quotes them to 2 significant figures)
    assert info.motor_output_rate == pytest.approx(r_mot, rel=0.15)
    assert info.attitude_rate == pytest.approx(r_att, rel=0.15)
    for f in flights:
        assert f.meta.source_kind == kind and f.meta.state_source == "autopilot_estimate"
        assert f.meta.noise_estimated and f.meta.noise
        assert set(f.available_states()) >= {"phi", "theta", "psi", "w1", "w2", "w3"}
        assert np.all((f.U >= 0) & (f.U <= 1))
        assert np.all(np.abs(np.diff(f.states["psi"].to_numpy())) < 1.0)  # unwrapped
        if {"gyro_x", "gyro_y", "gyro_z"} <= set(f.measurements.columns):
            # units of the body-rate estimate vs the raw gyro: a unit error is a factor 57 (deg) or 100
            # (centideg). RMS, not correlation: at 1-10 Hz the two are sampled at different instants of a
            # vibrating signal (filtering and sampling change the RMS by < 2x: 0.64-1.61 on these logs)
            w = f.states[["w1", "w2", "w3"]].to_numpy()
            g = f.measurements[["gyro_x", "gyro_y", "gyro_z"]].to_numpy()
            ratio = float(np.sqrt(np.sum(w * w) / np.sum(g * g)))
            assert 0.5 < ratio < 2.0, (f.meta.mission, ratio)


_RAW: dict[str, object] = {}


def _raw_log(name: str):  # noqa: ANN202
    from quadflow.sources.logs import _raw

    if name not in _RAW:
        _RAW[name] = _raw(_need(name))
    return _RAW[name]


def _threshold_runs(name: str) -> list[tuple[float, float]]:
    """SOURCES.md's airborne measure on the raw motor outputs: runs where the mean output of motors 1-4 is above
    35 % of the PWM range (each sample counts until the next one)."""
    raw = _raw_log(name)
    m, tc = raw.series["motors"], raw.thrust_curve
    on = tc.fraction(m.v).mean(axis=1) > 0.35
    runs, start = [], None
    for k in range(m.n):
        if on[k] and start is None:
            start = m.t[k]
        if not on[k] and start is not None:
            runs.append((float(start), float(m.t[k])))
            start = None
    if start is not None:
        runs.append((float(start), float(m.t[-1])))
    return runs


def _short_threshold_runs(name: str) -> float:
    """Seconds SOURCES.md's measure counts in isolated runs (more than 4 s from any other) shorter than 8 s."""
    runs = _threshold_runs(name)
    total = 0.0
    for i, (a, b) in enumerate(runs):
        near = [r for j, r in enumerate(runs) if j != i and (abs(r[0] - b) < 4.0 or abs(a - r[1]) < 4.0)]
        if b - a < 8.0 and not near:
            total += b - a
    return total


def test_airborne_vs_sources_threshold() -> None:
    """The 2018 tlog: SOURCES.md's 371 s is its threshold measure (reproduced here within 2 s); every flight edge
    quadflow finds is within 2 s of a threshold edge, and the only threshold run without a flight is a 6 s run at
    829.6 s: motors at 0.55 of hover thrust with the attitude frozen (on the ground) for ~3 s, then a hop shorter
    than the 5 s minimum segment."""
    name = "2018-09-25 15-36-53.tlog"
    runs = _threshold_runs(name)
    assert sum(b - a for a, b in runs) == pytest.approx(REAL[name][1], abs=2.0)
    info, _ = _read(name)
    edges = [e for r in runs for e in r]
    for a, b, _ in info.segments:
        assert min(abs(a - e) for e in edges) <= 2.0 and min(abs(b - e) for e in edges) <= 2.0, (a, b)
    lone = [r for r in runs if not any(a <= r[1] and r[0] <= b for a, b, _ in info.segments)]
    assert [round(a) for a, _ in lone] == [830] and 4.0 < lone[0][1] - lone[0][0] < 8.0, lone


@pytest.mark.parametrize("name", ["16.BIN", "log171.bin"])
def test_takeoff_after_the_motors_spin_up(name: str) -> None:
    """The take-off is where the vehicle leaves the ground, after the motors have spun up (thrust from idle to
    half of the flight's mean), not at the first motor activity; within 2 s of SOURCES.md's threshold edge."""
    info, flights = _read(name)
    f = flights[0]
    t0 = f.meta.segment[0]
    raw = _raw_log(name)
    m, tc = raw.series["motors"], raw.thrust_curve
    thrust = tc.thrust(m.v).mean(axis=1)
    active = np.flatnonzero(tc.throttle(m.v).mean(axis=1) > 0.15)
    first_active = float(m.t[active[0]])
    mean = f.meta.extra["hover"]["thrust_fraction_mean"]
    spun_up = float(m.t[np.flatnonzero((m.t >= first_active) & (thrust >= 0.5 * mean))[0]])
    assert first_active < spun_up <= t0, (first_active, spun_up, t0)
    assert t0 == pytest.approx(_threshold_runs(name)[0][0], abs=2.0)
    assert f.meta.extra["airborne"]["ground_before_s"] > 0.3


# hover: mean thrust fraction of motors 1-4 while airborne (what the data imply) vs the autopilot's figures.
# Collective outputs logged over the same samples (CTUN.ThO, VFR_HUD.throttle, CTUN.ThrOut) differ from the
# mean of the motors only by the thrust model and rounding: 5 % (VFR_HUD: integer percent, +-0.02 absolute).
# Learned/configured hover parameters describe level hover, the segment mean includes climbs and tilt: 10 %
# (MOT_THST_HOVER), 12 % (PX4 1.9 MPC_THR_HOVER is a setting, not learned).
HOVER = [
    ("dataflash-sample-1.bin", "CTUN.ThO_median", 0.05, None),
    ("dataflash-sample-1.bin", "CTUN.ThH_median", 0.05, None),
    ("dataflash-sample-1.bin", "MOT_THST_HOVER_at_boot", 0.10, None),  # hover learning on: the stored figure
    ("mav.tlog", "MOT_THST_HOVER_at_boot", 0.10, None),
    ("mav.tlog", "VFR_HUD.throttle_median", None, 0.02),
    ("2018-09-25 15-36-53.tlog", "VFR_HUD.throttle_median", None, 0.02),
    ("2018-09-25 15-36-53.tlog", "MOT_THST_HOVER_at_boot", 0.10, None),
    ("esc_status_log.ulg", "MPC_THR_HOVER", 0.12, None),
    ("16.BIN", "CTUN.ThrOut_median", 0.05, None),
    ("16.BIN", "TRIM_THROTTLE", 0.10, None),
    # ArduCopter 3.3 ThrOut is the curve's demand T / lift_max: with battery compensation (log171) it exceeds
    # the thrust fraction by the battery factor lift_max ~ 0.9: 10 %
    ("log171.bin", "CTUN.ThrOut_median", 0.10, None),
    ("log171.bin", "THR_MID", 0.10, None),
]


@pytest.mark.parametrize("name,ref,rel,abs_", HOVER)
def test_hover_thrust_vs_reference(name: str, ref: str, rel: float | None, abs_: float | None) -> None:
    info, flights = _read(name)
    if not ref.endswith("_median"):
        # one parameter for the whole log (MOT_THST_HOVER is saved from the previous flight and keeps learning;
        # the battery drains between segments): compare the duration-weighted mean over all segments
        w = np.array([f.duration for f in flights])
        implied = float(np.sum(w * [f.meta.extra["hover"]["thrust_fraction_mean"] for f in flights]) / w.sum())
        cases = [("all segments", implied, flights[0].meta.references[ref])]
    else:
        # a logged collective output: its median over the same segment (segments of >= 20 s: short hops
        # hold a few samples of a 1-4 Hz telemetry stream)
        segs = [f for f in flights if f.duration >= 20.0] or flights
        cases = [(f.meta.mission, f.meta.extra["hover"]["thrust_fraction_mean"], f.meta.references[ref])
                 for f in segs]
    for what, implied, r in cases:
        if rel is not None:
            assert implied == pytest.approx(r, rel=rel), (what, implied, r)
        else:
            assert implied == pytest.approx(r, abs=abs_), (what, implied, r)


def test_esc_rpm_kept_as_rotor_speed() -> None:
    _, flights = _read("esc_status_log.ulg")
    meas = flights[0].measurements
    assert {"rotor1_speed", "rotor4_speed"} <= set(meas.columns)
    assert flights[0].meta.units["rotor1_speed"] == "rad/s"
    # SOURCES.md: airborne medians about 2270-2510 rpm -> 238-263 rad/s (+-10 % for resampling)
    med = np.median(meas[["rotor1_speed", "rotor2_speed", "rotor3_speed", "rotor4_speed"]].to_numpy(), axis=0)
    assert np.all((med > 2270 * 0.9 * math.pi / 30) & (med < 2510 * 1.1 * math.pi / 30)), med


def test_accelerometer_is_flu_specific_force() -> None:
    _, flights = _read("dataflash-sample-1.bin")
    acc_z = flights[0].measurements["acc_z"].to_numpy()
    assert np.median(acc_z) == pytest.approx(9.81, rel=0.1)


def test_format_info_and_ingest(tmp_path: Path) -> None:
    info, flights = _read("mav.tlog")
    text = format_info(info)
    assert "tlog" in text and "segments    1 airborne" in text and "MOT_THST_HOVER" in text
    paths = ingest(LOGS / "mav.tlog", tmp_path / "out")
    assert [p.name for p in paths] == ["mav_tlog_seg1.flight.npz"]
    back = Flight.load(paths[0])
    np.testing.assert_array_equal(back.U, flights[0].U)
    assert back.meta.mission == "segment 1"


def test_ingest_logs_differing_only_in_extension_do_not_collide(tmp_path: Path) -> None:
    """a.log and a.tlog ingested into one folder give a_log_seg1 and a_tlog_seg1 (the extension is in the name)."""
    src = tmp_path / "src"
    src.mkdir()
    text = _text_log(src / "a.log")
    shutil.copy(_need("mav.tlog"), src / "a.tlog")
    out = tmp_path / "out"
    p_log = ingest(text, out)
    p_tlog = ingest(src / "a.tlog", out)
    assert [p.name for p in p_log] == ["a_log_seg1.flight.npz"]
    assert [p.name for p in p_tlog] == ["a_tlog_seg1.flight.npz"]
    assert Flight.load(p_log[0]).meta.source_kind != Flight.load(p_tlog[0]).meta.source_kind


@pytest.mark.parametrize("name", ["16.BIN", "dataflash-sample-1.bin"])
def test_mixer_signs_match_the_measured_rotation(name: str) -> None:
    """Frames, motor numbering and spin directions together: the torque the layout predicts from u^2 must
    correlate positively with the angular acceleration of the autopilot's rate estimate on every axis.

    A sign error in the FRD->FLU flip or a wrong motor order makes a correlation negative; uncorrelated
    series of these lengths (2600-6800 samples) give |r| < 2/sqrt(n) < 0.04, so r > 0.1 is a clear signal.
    The logs with the strongest excitation at >= 10 Hz motor outputs are used (the others: |r| < 0.15).
    """
    from quadflow.params import ARDUPILOT_QUAD_PLUS

    _, flights = _read(name)
    f = flights[0]
    dw = np.gradient(f.states[["w1", "w2", "w3"]].to_numpy(), f.t, axis=0)

    def corr(layout) -> np.ndarray:  # noqa: ANN001
        tau = (f.U**2) @ layout.mixer_matrix().T
        return np.array([np.corrcoef(tau[:, i + 1], dw[:, i])[0, 1] for i in range(3)])

    r = corr(f.meta.layout)
    assert np.all(r > 0.1), r
    # the '+' layout (the wrong numbering for these X frames) explains roll and pitch less well
    assert np.all(r[:2] > corr(ARDUPILOT_QUAD_PLUS)[:2]), (r, corr(ARDUPILOT_QUAD_PLUS))


# ---------------------------------------------------------------------------------------------------- layout
_SOURCE_MODULES = ("quadflow.sources.logs", "quadflow.sources.tlog", "quadflow.sources.dataflash",
                   "quadflow.sources.ulog", "quadflow.sources.rawlog", "quadflow.sources.bytescan",
                   "quadflow.sources.airborne", "quadflow.sources.convert", "quadflow.autopilots.ardupilot",
                   "quadflow.autopilots.px4", "quadflow.autopilots.common", "quadflow.writers")


def _quadflow_imports(module: str) -> set[str]:
    """The quadflow modules ``module`` imports anywhere in its source (top level or inside functions)."""
    import ast
    import importlib.util

    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin is not None
    tree = ast.parse(Path(spec.origin).read_text())
    package = module if spec.submodule_search_locations else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            names = [name] + [f"{name}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n.startswith("quadflow.") and _is_module(n)}
    return out


def _is_module(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, AttributeError, ValueError):  # a name imported from a module, not a submodule
        return False


@pytest.mark.parametrize("module", _SOURCE_MODULES)
def test_each_source_module_imports_alone_without_a_cycle(module: str) -> None:
    """Each reader, the autopilot conventions and the writers import in a fresh interpreter on their own, and no
    chain of their quadflow imports leads back to the module (the tlog/ulog readers used to import each other)."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    seen: set[str] = set()
    stack = [(module, (module,))]
    while stack:
        mod, chain = stack.pop()
        for dep in _quadflow_imports(mod):
            if dep == module:
                pytest.fail(f"import cycle: {' -> '.join(chain + (dep,))}")
            if dep not in seen and (dep.startswith("quadflow.sources") or dep.startswith("quadflow.autopilots")
                                    or dep.startswith("quadflow.writers")):
                seen.add(dep)
                stack.append((dep, chain + (dep,)))


def test_autopilot_conventions_import_no_reader_or_writer() -> None:
    for mod in ("quadflow.autopilots.ardupilot", "quadflow.autopilots.px4", "quadflow.autopilots.common"):
        deps = _quadflow_imports(mod)
        assert not {d for d in deps if d.split(".")[:3] in (["quadflow", "sources", "tlog"],
                                                           ["quadflow", "sources", "dataflash"],
                                                           ["quadflow", "sources", "ulog"])
                    or d.startswith("quadflow.writers")}, deps
