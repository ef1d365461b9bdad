"""Tests of quadflow.writers: the files are read back directly with pymavlink and pyulog (the firmware
conventions, independent of quadflow's readers) and, where quadflow's reader exists, round-tripped through
``quadflow.sources.logs.read_log``.

Tolerances are the formats' own quantisation:
- float32 fields (MAVLink, ULog, DataFlash 'f'): relative 2**-23 ~ 1.2e-7 -> atol 1e-6 on values of order 1-10;
- DataFlash 'c'/'C' centi-degree int16/uint16: 0.005 deg = 8.7e-5 rad;
- PWM whole microseconds: 0.5 us over (PWM_MAX - PWM_MIN)(SPIN_MAX - SPIN_MIN) = 800 us -> u to 6.25e-4;
- DataFlash Lat/Lng 1e-7 deg: 1.1 cm north, 0.7 cm east at 52 deg N -> 1.5e-2 m;
- timestamps whole microseconds (MAVLink time_boot_ms whole milliseconds).
"""

from __future__ import annotations

import collections
import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from quadflow import TABLE1, Flight, FlightMeta, QuadModel
from quadflow import writers as W
from quadflow.autopilots.common import thrust_curve_inverse
from quadflow.errors import ConfigError, QuadflowError
from quadflow.params import ARDUPILOT_QUAD_PLUS, ARDUPILOT_QUAD_X, PLUS_PAPER, PX4_QUAD_X, RotorLayout
from quadflow.writers.common import specific_force_frd, wrap_pi

F32 = 1e-6
CDEG = math.radians(0.005) + 1e-9
EPOCH_US = int(W.DEFAULT_EPOCH_S * 1e6)
BOOT_US = int(W.DEFAULT_BOOT_TIME_S * 1e6)


# ---------------------------------------------------------------------------------------------------- flights
def sim_flight(layout: RotorLayout = ARDUPILOT_QUAD_X, rate: float = 50.0, duration: float = 4.0) -> Flight:
    """A short open-loop flight with QuadModel.simulate (not the co-simulation): airborne from t = 0 at z = 2 m,
    commands near hover with small cosine torques, yaw starting at 3.0 rad and turning at 0.3 rad/s so that the
    autopilot yaw (-psi, wrapped) crosses -pi."""
    model = QuadModel(layout)
    th = TABLE1.groups()
    dt = 1.0 / rate
    n = int(round(duration * rate)) + 1
    t = np.arange(n) * dt
    uh2 = model.hover_command(th) ** 2
    tq = np.column_stack([0.02 * np.cos(2 * np.pi * 0.7 * t), 0.02 * np.cos(2 * np.pi * 0.9 * t),
                          0.03 * np.cos(2 * np.pi * 0.5 * t)])
    rhs = np.column_stack([4 * uh2 * (1 + 0.03 * np.sin(2 * np.pi * 0.4 * t)), tq])
    u = np.sqrt(rhs @ np.linalg.pinv(layout.mixer_matrix()).T)
    s0 = np.zeros(12)
    s0[2], s0[8], s0[11] = 2.0, 3.0, 0.3
    states = model.simulate(s0, u[:-1], dt, th)
    meta = FlightMeta(source_kind="python_model", layout=layout, true_params=TABLE1,
                      mission="test_writers open-loop QuadModel.simulate (not the co-simulation)")
    return Flight(t, u, states, None, meta)


@pytest.fixture(scope="module")
def flight() -> Flight:
    return sim_flight(duration=6.0)  # longer than read_log's default min_segment (5 s)


@pytest.fixture(scope="module")
def cosim_flight() -> Flight:
    from quadflow.control import Excitation
    from quadflow.sources import cosim

    return cosim.fly("paper", layout=ARDUPILOT_QUAD_X, dt=0.02, duration=15.0, noise={},
                     excitation=Excitation(amplitude=0.02, f_max=8.0), seed=3)


def ned(flight: Flight) -> dict[str, np.ndarray]:
    """The Flight's states in NED/FRD, computed independently of the writer (DESIGN §7)."""
    s = flight.S
    return {"pos": s[:, 0:3] * [1, -1, -1], "vel": s[:, 3:6] * [1, -1, -1],
            "euler": s[:, 6:9] * [1, -1, -1], "rates": s[:, 9:12] * [1, -1, -1]}


def wrapdiff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


def ardupilot_u(pwm: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """ArduPilot's normalisation (AP_MotorsMulticopter::output_to_pwm, thrust_to_actuator and the thrust curve
    inverted), then u = sqrt(thrust fraction)."""
    act = (pwm - p["MOT_PWM_MIN"]) / (p["MOT_PWM_MAX"] - p["MOT_PWM_MIN"])
    a = (act - p["MOT_SPIN_MIN"]) / (p["MOT_SPIN_MAX"] - p["MOT_SPIN_MIN"])
    e = p["MOT_THST_EXPO"]
    return np.sqrt((1 - e) * a + e * a * a)


def read_mav(path: Path) -> dict[str, list]:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    out: dict[str, list] = collections.defaultdict(list)
    while True:
        m = conn.recv_match()
        if m is None:
            break
        out[m.get_type()].append(m)
    conn.close()
    return out


def rot(e: np.ndarray) -> np.ndarray:
    """ZYX rotation matrix Rz(psi) Ry(theta) Rx(phi), body to world."""
    ph, th, ps = e
    rx = np.array([[1, 0, 0], [0, np.cos(ph), -np.sin(ph)], [0, np.sin(ph), np.cos(ph)]])
    ry = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    rz = np.array([[np.cos(ps), -np.sin(ps), 0], [np.sin(ps), np.cos(ps), 0], [0, 0, 1]])
    return rz @ ry @ rx


def quat_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# ---------------------------------------------------------------------------------------------------- the test flight
def test_sim_flight_exercises_the_formats(flight: Flight) -> None:
    """The test flight must tilt, turn and cross the yaw wrap, or the checks below prove little."""
    s = flight.S
    assert np.abs(s[:, 6]).max() > 0.02 and np.abs(s[:, 7]).max() > 0.02
    yaw_ned = wrap_pi(-s[:, 8])
    assert np.any(np.abs(np.diff(yaw_ned)) > np.pi), "yaw should cross the +-pi wrap"
    assert 0.5 < flight.U.min() and flight.U.max() < 0.9


# ---------------------------------------------------------------------------------------------------- conversions
def test_frame_flip_is_a_rotation_by_pi_about_x(flight: Flight) -> None:
    """T R(phi, theta, psi) T = R(phi, -theta, -psi): the writer's Euler map keeps the physical attitude."""
    T = np.diag([1.0, -1.0, -1.0])
    for e in flight.S[::37, 6:9]:
        np.testing.assert_allclose(T @ rot(e) @ T, rot(e * [1, -1, -1]), atol=1e-12)


def test_quaternion_matches_rotation_matrix(rng: np.random.Generator) -> None:
    e = rng.uniform([-1, -1.4, -3.1], [1, 1.4, 3.1], size=(50, 3))
    q = W.euler_to_quaternion(e[:, 0], e[:, 1], e[:, 2])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    for qi, ei in zip(q, e):
        np.testing.assert_allclose(quat_rot(qi), rot(ei), atol=1e-12)


@pytest.mark.parametrize("expo", [0.0, 0.3, 0.65, 1.0])
def test_ardupilot_pwm_inverts_the_reader_normalisation(expo: float) -> None:
    u = np.linspace(0.0, 1.0, 2001)
    p = {**W.ARDUPILOT_DEFAULTS, "MOT_THST_EXPO": expo}
    pwm = W.ardupilot_pwm_from_u(u, p)
    assert pwm.dtype.kind == "i" and pwm.min() == 1150 and pwm.max() == 1950
    back = ardupilot_u(pwm.astype(float), p)
    # quantisation: 0.5 us in PWM -> da = 0.5/800; du = dT/(2u) with dT = (1 - e + 2 e a) da
    a = thrust_curve_inverse(u * u, expo)
    # (first order; x1.1 covers the curvature of sqrt at a half-microsecond tie)
    bound = 1.1 * (1 - expo + 2 * expo * a) * (0.5 / 800) / (2 * np.maximum(u, 1e-3)) + 1e-9
    ok = u > 0.05  # near u = 0 sqrt amplifies the quantum; checked separately
    assert np.all(np.abs(back - u)[ok] <= bound[ok])
    assert abs(back[0]) < 0.03


def test_px4_thrust_and_pwm() -> None:
    u = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(W.px4_thrust_from_u(u), u * u)
    pwm = W.px4_pwm_from_u(u, W.PX4_DEFAULTS)
    np.testing.assert_array_equal(pwm, np.rint(1000 + 1000 * u))  # THR_MDL_FAC = 1: signal = u
    p = {**W.PX4_DEFAULTS, "THR_MDL_FAC": 0.4}
    s = (W.px4_pwm_from_u(u, p) - 1000) / 1000
    np.testing.assert_allclose(0.4 * s * s + 0.6 * s, u * u, atol=1.5 * 0.5e-3)


# ---------------------------------------------------------------------------------------------------- tlog
def test_tlog_read_by_pymavlink(flight: Flight, tmp_path: Path) -> None:
    path = W.write_tlog(flight, tmp_path / "f.tlog")
    msgs = read_mav(path)
    n = flight.n
    for typ in ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"):
        assert len(msgs[typ]) == n, typ
    assert len(msgs["HEARTBEAT"]) == 7  # t = 0, 1, ..., 5 s and the last sample (t = 6 s)
    hb = msgs["HEARTBEAT"][0]
    assert hb.type == 2 and hb.autopilot == 3 and hb.base_mode & 128
    params = {m.param_id: m.param_value for m in msgs["PARAM_VALUE"]}
    assert params["FRAME_CLASS"] == 1 and params["FRAME_TYPE"] == 1 and params["MOT_THST_EXPO"] == 1.0
    assert params["MOT_THST_HOVER"] == pytest.approx(TABLE1.m * 9.81 / (4 * TABLE1.b), rel=1e-6)
    ref = ned(flight)
    att = msgs["ATTITUDE"]
    e = np.array([[m.roll, m.pitch, m.yaw] for m in att])
    r = np.array([[m.rollspeed, m.pitchspeed, m.yawspeed] for m in att])
    np.testing.assert_allclose(e[:, :2], ref["euler"][:, :2], atol=F32)
    assert np.all(np.abs(wrapdiff(e[:, 2], ref["euler"][:, 2])) < F32)
    assert e[:, 2].min() >= -np.pi and e[:, 2].max() < np.pi
    np.testing.assert_allclose(r, ref["rates"], atol=F32)
    lp = msgs["LOCAL_POSITION_NED"]
    np.testing.assert_allclose([[m.x, m.y, m.z] for m in lp], ref["pos"], atol=F32)
    np.testing.assert_allclose([[m.vx, m.vy, m.vz] for m in lp], ref["vel"], atol=F32)
    sv = msgs["SERVO_OUTPUT_RAW"]
    pwm = np.array([[m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] for m in sv], dtype=float)
    np.testing.assert_allclose(ardupilot_u(pwm, params), flight.U, atol=0.5 / 800 + 1e-9)
    # time: record stamps and time_boot_ms / time_usec on one boot clock
    ts = np.array([m._timestamp for m in att])
    np.testing.assert_allclose(ts - (EPOCH_US + BOOT_US) * 1e-6, flight.t, atol=2e-6)
    np.testing.assert_array_equal([m.time_boot_ms for m in att], np.rint(BOOT_US / 1000 + flight.t * 1000))
    np.testing.assert_array_equal([m.time_usec for m in sv], np.rint(BOOT_US + flight.t * 1e6))
    texts = " ".join(m.text for m in msgs["STATUSTEXT"])
    assert "quadflow" in texts and "not a real vehicle" in texts and "Frame: QUAD/X" in texts
    imu = msgs["RAW_IMU"]  # ArduPilot scales RAW_IMU: mG and mrad/s
    assert len(imu) == n
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in imu]) * 9.80665e-3  # mG of standard gravity
    np.testing.assert_allclose(acc, specific_force_frd(flight.t, flight.S[:, 3:6], flight.S[:, 6:9]),
                               atol=0.5 * 9.80665e-3 + 1e-9)
    np.testing.assert_allclose(np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu]) * 1e-3, ref["rates"],
                               atol=0.5e-3 + 1e-9)


def test_tlog_px4(flight: Flight, tmp_path: Path) -> None:
    path = W.write_tlog(flight.with_meta(layout=PX4_QUAD_X), tmp_path / "p.tlog", autopilot="px4")
    msgs = read_mav(path)
    assert msgs["HEARTBEAT"][0].autopilot == 12
    pv = {m.param_id: m for m in msgs["PARAM_VALUE"]}
    sa = pv["SYS_AUTOSTART"]
    assert sa.param_type == 6  # MAV_PARAM_TYPE_INT32, sent byte-wise in the float as PX4 does
    assert struct.unpack("<i", struct.pack("<f", sa.param_value))[0] == 4001
    assert pv["THR_MDL_FAC"].param_value == 1.0 and pv["THR_MDL_FAC"].param_type == 9
    pwm = np.array([[m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] for m in msgs["SERVO_OUTPUT_RAW"]])
    np.testing.assert_allclose((pwm - 1000) / 1000, flight.U, atol=0.5e-3 + 1e-9)


def test_written_file_is_world_readable(flight: Flight, tmp_path: Path) -> None:
    path = W.write_tlog(flight, tmp_path / "a.tlog")
    assert path.stat().st_mode & 0o777 == 0o644


def test_tlog_is_deterministic(flight: Flight, tmp_path: Path) -> None:
    a = W.write_tlog(flight, tmp_path / "a.tlog").read_bytes()
    b = W.write_tlog(flight, tmp_path / "b.tlog").read_bytes()
    assert a == b


# ---------------------------------------------------------------------------------------------------- DataFlash
def test_dataflash_read_by_dfreader(flight: Flight, tmp_path: Path) -> None:
    from pymavlink import DFReader

    path = W.write_dataflash(flight, tmp_path / "f.bin")
    df = DFReader.DFReader_binary(str(path))
    rows: dict[str, list] = collections.defaultdict(list)
    while True:
        m = df.recv_msg()
        if m is None:
            break
        rows[m.get_type()].append(m)
    n = flight.n
    for typ in ("ATT", "RATE", "XKF1", "POS", "RCOU", "CTUN"):
        assert len(rows[typ]) == n, typ
    p = df.params
    assert p["FRAME_CLASS"] == 1 and p["FRAME_TYPE"] == 1
    ref = ned(flight)
    deg = np.degrees
    att = rows["ATT"]
    np.testing.assert_array_equal([m.TimeUS for m in att], np.rint(BOOT_US + flight.t * 1e6))
    np.testing.assert_allclose([m.Roll for m in att], deg(ref["euler"][:, 0]), atol=0.005 + 1e-9)
    np.testing.assert_allclose([m.Pitch for m in att], deg(ref["euler"][:, 1]), atol=0.005 + 1e-9)
    yaw = np.array([m.Yaw for m in att])
    assert yaw.min() >= 0.0 and yaw.max() < 360.0
    assert np.all(np.abs(wrapdiff(np.radians(yaw), ref["euler"][:, 2])) <= CDEG)
    rate = rows["RATE"]
    np.testing.assert_allclose([[m.R, m.P, m.Y] for m in rate], deg(ref["rates"]), atol=1e-4)
    xk = rows["XKF1"]
    np.testing.assert_allclose([[m.PN, m.PE, m.PD] for m in xk], ref["pos"], atol=F32)
    np.testing.assert_allclose([[m.VN, m.VE, m.VD] for m in xk], ref["vel"], atol=F32)
    np.testing.assert_allclose([m.Roll for m in xk], [m.Roll for m in att])
    pos = rows["POS"]
    lat = np.array([m.Lat for m in pos])
    lng = np.array([m.Lng for m in pos])
    north = np.radians(lat - 52.0) * 6378137.0
    east = np.radians(lng - 5.0) * 6378137.0 * math.cos(math.radians(52.0))
    np.testing.assert_allclose(north, ref["pos"][:, 0], atol=1.5e-2)
    np.testing.assert_allclose(east, ref["pos"][:, 1], atol=1.5e-2)
    np.testing.assert_allclose([m.RelHomeAlt for m in pos], -ref["pos"][:, 2], atol=F32)
    pwm = np.array([[m.C1, m.C2, m.C3, m.C4] for m in rows["RCOU"]], dtype=float)
    np.testing.assert_allclose(ardupilot_u(pwm, p), flight.U, atol=0.5 / 800 + 1e-9)
    assert all(m.C5 == 0 for m in rows["RCOU"])
    assert [m.Id for m in rows["EV"]] == [10]
    msgs = " ".join(m.Message for m in rows["MSG"])
    assert "quadflow" in msgs and "Frame: QUAD/X" in msgs
    ctun = rows["CTUN"]
    np.testing.assert_allclose([m.ThO for m in ctun], np.mean(flight.U ** 2, axis=1), atol=F32)
    imu = rows["IMU"]
    np.testing.assert_allclose([[m.GyrX, m.GyrY, m.GyrZ] for m in imu], ref["rates"], atol=F32)
    np.testing.assert_allclose([[m.AccX, m.AccY, m.AccZ] for m in imu],
                               specific_force_frd(flight.t, flight.S[:, 3:6], flight.S[:, 6:9]), atol=1e-5)


def test_dataflash_also_opens_through_mavutil(flight: Flight, tmp_path: Path) -> None:
    from pymavlink import mavutil

    path = W.write_dataflash(flight, tmp_path / "f.bin")
    conn = mavutil.mavlink_connection(str(path))
    m = conn.recv_match(type="RCOU")
    assert m is not None and m.C1 > 1000


# ---------------------------------------------------------------------------------------------------- ULog
def test_ulog_read_by_pyulog(tmp_path: Path) -> None:
    from pyulog import ULog

    fl = sim_flight(layout=PX4_QUAD_X)
    path = W.write_ulog(fl, tmp_path / "f.ulg")
    ul = ULog(str(path))
    assert not ul.file_corruption
    d = {x.name: x.data for x in ul.data_list}
    n = fl.n
    ref = ned(fl)
    t_us = np.rint(BOOT_US + fl.t * 1e6)
    for topic in ("vehicle_attitude", "vehicle_angular_velocity", "vehicle_local_position", "actuator_motors",
                  "actuator_outputs"):
        np.testing.assert_array_equal(d[topic]["timestamp"], t_us, err_msg=topic)
    q = np.column_stack([d["vehicle_attitude"][f"q[{i}]"] for i in range(4)]).astype(float)
    for k in range(0, n, 17):  # the quaternion rotates FRD into NED exactly as the NED Euler angles do
        np.testing.assert_allclose(quat_rot(q[k]), rot(ref["euler"][k]), atol=1e-6)
    av = d["vehicle_angular_velocity"]
    np.testing.assert_allclose(np.column_stack([av[f"xyz[{i}]"] for i in range(3)]), ref["rates"], atol=F32)
    lp = d["vehicle_local_position"]
    np.testing.assert_allclose(np.column_stack([lp["x"], lp["y"], lp["z"]]), ref["pos"], atol=F32)
    np.testing.assert_allclose(np.column_stack([lp["vx"], lp["vy"], lp["vz"]]), ref["vel"], atol=F32)
    assert np.all(np.abs(wrapdiff(lp["heading"], ref["euler"][:, 2])) < F32)
    am = d["actuator_motors"]
    ctrl = np.column_stack([am[f"control[{i}]"] for i in range(4)]).astype(float)
    np.testing.assert_allclose(np.sqrt(ctrl), fl.U, atol=F32)
    assert np.all(np.isnan(am["control[4]"]))
    ao = d["actuator_outputs"]
    assert np.all(ao["noutputs"] == 4)
    pwm = np.column_stack([ao[f"output[{i}]"] for i in range(4)]).astype(float)
    np.testing.assert_allclose((pwm - 1000) / 1000, fl.U, atol=0.5e-3 + 1e-9)
    sc = d["sensor_combined"]
    np.testing.assert_allclose(np.column_stack([sc[f"gyro_rad[{i}]"] for i in range(3)]), ref["rates"], atol=F32)
    acc = np.column_stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)]).astype(float)
    # physics: the model has no drag, so the specific force is (0, 0, b/m sum u^2) in FLU = (0, 0, -that) in FRD;
    # the writer's interval-mean IMU differs by the rotation during one sample, at most |w| dt |f|
    f_model = TABLE1.b / TABLE1.m * np.sum(fl.U ** 2, axis=1)
    bound = np.abs(fl.S[:, 9:12]).max() * fl.dt * f_model.max() + 1e-4
    np.testing.assert_allclose(acc[:-1, 0:2], 0.0, atol=bound)
    np.testing.assert_allclose(acc[:-1, 2], -f_model[:-1], atol=bound)
    assert np.all(sc["gyro_integral_dt"] == 20000)
    assert not np.any(d["vehicle_land_detected"]["landed"])
    assert np.all(d["vehicle_status"]["arming_state"] == 2)
    p = ul.initial_parameters
    assert p["SYS_AUTOSTART"] == 4001 and isinstance(p["SYS_AUTOSTART"], int)
    assert p["PWM_MAIN_MIN"] == 1000 and p["PWM_MAIN_MAX"] == 2000 and p["THR_MDL_FAC"] == 1.0
    assert p["MPC_THR_HOVER"] == pytest.approx(TABLE1.m * 9.81 / (4 * TABLE1.b), rel=1e-6)
    assert ul.msg_info_dict["ver_hw"] == "QUADFLOW_SIM" and "not a real vehicle" in ul.msg_info_dict["quadflow_note"]


def test_ulog_parameter_overrides(tmp_path: Path) -> None:
    from pyulog import ULog

    fl = sim_flight(layout=PX4_QUAD_X, duration=1.0)
    path = W.write_ulog(fl, tmp_path / "o.ulg", params={"PWM_MAIN_MIN": 1100.0, "THR_MDL_FAC": 0.5, "MY_PARAM": 3})
    ul = ULog(str(path))
    p = ul.initial_parameters
    assert p["PWM_MAIN_MIN"] == 1100 and isinstance(p["PWM_MAIN_MIN"], int)  # stays PX4's int32
    assert p["MY_PARAM"] == 3 and p["THR_MDL_FAC"] == 0.5
    ao = {x.name: x.data for x in ul.data_list}["actuator_outputs"]
    s = (ao["output[0]"].astype(float) - 1100) / 900
    np.testing.assert_allclose(0.5 * s * s + 0.5 * s, fl.U[:, 0] ** 2, atol=0.5 / 900 * 1.5)
    with pytest.raises(ConfigError, match="int32"):
        W.write_ulog(fl, tmp_path / "x.ulg", params={"PWM_MAIN_MAX": 1999.5})


def test_ulog_survives_pyulog_rewrite(tmp_path: Path) -> None:
    """pyulog parses the file and writes it back (ULog.write_ulog); the re-read data are identical."""
    from pyulog import ULog

    path = W.write_ulog(sim_flight(layout=PX4_QUAD_X, duration=1.0), tmp_path / "f.ulg")
    a = ULog(str(path))
    a.write_ulog(str(tmp_path / "g.ulg"))
    b = ULog(str(tmp_path / "g.ulg"))
    assert a.initial_parameters == b.initial_parameters
    da = {x.name: x.data for x in a.data_list}
    db = {x.name: x.data for x in b.data_list}
    assert da.keys() == db.keys()
    for name in da:
        for col in da[name]:
            np.testing.assert_array_equal(da[name][col], db[name][col], err_msg=f"{name}.{col}")


# ---------------------------------------------------------------------------------------------------- layouts
def test_paper_plus_refused_unless_remapped(tmp_path: Path) -> None:
    fl = sim_flight(layout=PLUS_PAPER, duration=1.0)
    with pytest.raises(ConfigError, match="remap_motors=True"):
        W.write_tlog(fl, tmp_path / "a.tlog")
    with pytest.raises(ConfigError, match="remap_motors=True"):
        W.write_dataflash(fl, tmp_path / "a.bin")
    with pytest.raises(ConfigError, match="no equivalent"):
        W.write_ulog(fl, tmp_path / "a.ulg")
    assert not list(tmp_path.iterdir())
    path = W.write_tlog(fl, tmp_path / "a.tlog", remap_motors=True)
    msgs = read_mav(path)
    params = {m.param_id: m.param_value for m in msgs["PARAM_VALUE"]}
    assert params["FRAME_TYPE"] == 0
    pwm = np.array([[m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] for m in msgs["SERVO_OUTPUT_RAW"]],
                   dtype=float)
    u_ap = ardupilot_u(pwm, params)
    # ArduPilot quad + motor j is paper rotor perm[j]: 1 right = paper 4, 2 left = 2, 3 front = 1, 4 rear = 3
    np.testing.assert_allclose(u_ap, fl.U[:, [3, 1, 0, 2]], atol=0.5 / 800 + 1e-9)
    # geometry check of that permutation against the presets
    for j, i in enumerate([3, 1, 0, 2]):
        assert PLUS_PAPER.yaw_sign[i] == ARDUPILOT_QUAD_PLUS.yaw_sign[j]
        np.testing.assert_allclose(PLUS_PAPER.xy[i], ARDUPILOT_QUAD_PLUS.xy[j], atol=1e-12)


def test_layout_without_equivalent_refused(tmp_path: Path) -> None:
    wide = RotorLayout("wide_x", ((0.8, -0.6), (-0.8, 0.6), (0.8, 0.6), (-0.8, -0.6)), (-1, -1, 1, 1))
    fl = sim_flight(layout=wide, duration=1.0)
    for fn, name in ((W.write_tlog, "a.tlog"), (W.write_dataflash, "a.bin"), (W.write_ulog, "a.ulg")):
        with pytest.raises(ConfigError, match="no equivalent"):
            fn(fl, tmp_path / name)
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------------- bad input
def test_rotor_speed_flight_refused(flight: Flight, tmp_path: Path) -> None:
    fl = Flight(flight.t, flight.U * 800.0, flight.S, None,
                FlightMeta(source_kind="python_model", layout=ARDUPILOT_QUAD_X, input_kind="rotor_speed"))
    for fn, name in ((W.write_tlog, "a.tlog"), (W.write_dataflash, "a.bin"), (W.write_ulog, "a.ulg")):
        with pytest.raises(ConfigError, match="rotor_speed"):
            fn(fl, tmp_path / name)


def test_bad_inputs_refused(flight: Flight, tmp_path: Path) -> None:
    u = flight.U.copy()
    u[5, 2] = 1.2
    over = Flight(flight.t, u, flight.S, None, flight.meta)
    with pytest.raises(ConfigError, match=r"u3 = 1.2 .* outside \[0, 1\]"):
        W.write_tlog(over, tmp_path / "a.tlog")
    s = flight.states
    s["vx"] = np.nan
    nostate = Flight(flight.t, flight.U, s, None, flight.meta)
    with pytest.raises(ConfigError, match="lacks states \\['vx'\\]"):
        W.write_dataflash(nostate, tmp_path / "a.bin")
    with pytest.raises(ConfigError, match=r"must end in \.ulg"):
        W.write_ulog(flight.with_meta(layout=PX4_QUAD_X), tmp_path / "a.tlog")
    with pytest.raises(ConfigError, match="MOT_SPIN_MIN"):
        W.write_tlog(flight, tmp_path / "a.tlog", params={"MOT_SPIN_MIN": 0.99})
    with pytest.raises(ConfigError, match="not an autopilot parameter name"):
        W.write_tlog(flight, tmp_path / "a.tlog", params={"mot_pwm_min": 1100})
    with pytest.raises(ConfigError, match="autopilot must be"):
        W.write_tlog(flight, tmp_path / "a.tlog", autopilot="betaflight")
    with pytest.raises(ConfigError, match="values must be"):
        W.write_ulog(flight.with_meta(layout=PX4_QUAD_X), tmp_path / "a.ulg", values="truth")
    with pytest.raises(ConfigError, match="must be a quadflow Flight"):
        W.write_tlog(flight.to_frame(), tmp_path / "a.tlog")  # type: ignore[arg-type]
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_old_file_and_no_temp(flight: Flight, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    path = W.write_dataflash(flight, tmp_path / "a.bin")
    before = path.read_bytes()

    def boom(src: str, dst: str) -> None:
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(QuadflowError, match="simulated"):  # quadflow._atomic: OSError -> QuadflowError
        W.write_dataflash(flight, path, params={"MOT_PWM_MIN": 1100.0})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_measured_values_written(tmp_path: Path, rng: np.random.Generator) -> None:
    fl = sim_flight(duration=1.0)
    noisy = fl.S[:, 0] + rng.normal(0, 0.05, fl.n)
    fl = Flight(fl.t, fl.U, fl.S, {"x": noisy}, fl.meta)
    lp = read_mav(W.write_tlog(fl, tmp_path / "m.tlog", values="measured"))["LOCAL_POSITION_NED"]
    np.testing.assert_allclose([m.x for m in lp], noisy, atol=F32)
    np.testing.assert_allclose([m.y for m in lp], -fl.S[:, 1], atol=F32)  # no measurement: the state


# ---------------------------------------------------------------------------------------------------- round trip


def _compare(orig: Flight, back: Flight, *, angle_tol: float, u_tol: float, what: str) -> dict[str, float]:
    """Assert the read-back Flight equals the written one within the stated tolerances; return the errors."""
    assert back.meta.sample_rate == pytest.approx(orig.meta.sample_rate), what
    assert abs(back.n - orig.n) <= 1, f"{what}: {back.n} samples read, {orig.n} written"
    n = min(back.n, orig.n)
    np.testing.assert_allclose(back.t[:n], orig.t[:n], atol=1e-6, err_msg=what)
    err = {}
    err["u"] = float(np.abs(back.U[:n] - orig.U[:n]).max())
    s0, s1 = orig.S[:n], back.S[:n]
    err["pos"] = float(np.abs(s1[:, 0:3] - s0[:, 0:3]).max())
    err["vel"] = float(np.abs(s1[:, 3:6] - s0[:, 3:6]).max())
    err["angles"] = float(np.abs(wrapdiff(s1[:, 6:9], s0[:, 6:9])).max())
    err["rates"] = float(np.abs(s1[:, 9:12] - s0[:, 9:12]).max())
    assert err["u"] <= u_tol, f"{what}: u error {err['u']}"
    assert err["pos"] <= 1e-5 and err["vel"] <= 1e-5, f"{what}: {err}"
    assert err["angles"] <= angle_tol, f"{what}: {err}"
    assert err["rates"] <= 1e-5, f"{what}: {err}"
    # the reader unwraps yaw: no 2 pi jumps left
    assert np.abs(np.diff(back.S[:, 8])).max() < 1.0, what
    return err


@pytest.mark.parametrize("fmt", ["tlog", "bin", "ulg"])
def test_round_trip_through_read_log(fmt: str, cosim_flight: Flight, flight: Flight, tmp_path: Path) -> None:
    from quadflow.sources.logs import read_log

    errors = {}
    for name, fl in (("cosim", cosim_flight), ("yaw-wrap", flight)):
        path = tmp_path / f"{name}.{fmt}"
        if fmt == "tlog":
            W.write_tlog(fl, path)
            tol_a, tol_u, lay = 2e-6, 0.5 / 800 / 0.6 + 1e-9, ARDUPILOT_QUAD_X
        elif fmt == "bin":
            W.write_dataflash(fl, path)
            tol_a, tol_u, lay = CDEG, 0.5 / 800 / 0.6 + 1e-9, ARDUPILOT_QUAD_X
        else:
            fl = fl.with_meta(layout=PX4_QUAD_X)
            W.write_ulog(fl, path)
            tol_a, tol_u, lay = 2e-6, 0.5e-3 / 0.6 + 1e-9, PX4_QUAD_X
        flights = read_log(path)
        assert len(flights) == 1, f"{path.name}: {len(flights)} segments"
        back = flights[0]
        np.testing.assert_allclose(back.meta.layout.xy, lay.xy, atol=1e-12)
        assert back.meta.layout.yaw_sign == lay.yaw_sign
        errors[name] = _compare(fl, back, angle_tol=tol_a, u_tol=tol_u, what=path.name)
        n = min(back.n, fl.n)
        acc = back.measurements[["acc_x", "acc_y", "acc_z"]].to_numpy()[:n]
        f_flu = specific_force_frd(fl.t, fl.S[:, 3:6], fl.S[:, 6:9])[:n] * [1, -1, -1]
        acc_tol = 0.5 * 9.80665e-3 + 1e-9 if fmt == "tlog" else 1e-5  # RAW_IMU is int16 mG
        np.testing.assert_allclose(acc, f_flu, atol=acc_tol, err_msg=f"{path.name} acc")
        np.testing.assert_allclose(back.meta.references.get("MOT_THST_HOVER", back.meta.references.get(
            "MPC_THR_HOVER")), TABLE1.m * 9.81 / (4 * TABLE1.b), rtol=1e-6)
    print(fmt, errors)


@pytest.mark.parametrize("fmt", ["tlog", "bin"])
def test_round_trip_paper_plus_remapped(fmt: str, tmp_path: Path) -> None:
    """The paper's '+' written as ArduPilot quad + reads back as that frame, u in ArduPilot's numbering."""
    from quadflow.sources.logs import read_log

    fl = sim_flight(layout=PLUS_PAPER, duration=6.0)
    path = tmp_path / f"plus.{fmt}"
    (W.write_tlog if fmt == "tlog" else W.write_dataflash)(fl, path, remap_motors=True)
    back = read_log(path)[0]
    np.testing.assert_allclose(back.meta.layout.xy, ARDUPILOT_QUAD_PLUS.xy, atol=1e-12)
    assert back.meta.layout.yaw_sign == ARDUPILOT_QUAD_PLUS.yaw_sign
    n = min(back.n, fl.n)
    assert np.abs(back.U[:n] - fl.U[:n][:, [3, 1, 0, 2]]).max() <= 0.5 / 800 / 0.6 + 1e-9


def test_round_trip_px4_tlog(tmp_path: Path) -> None:
    from quadflow.sources.logs import read_log

    fl = sim_flight(layout=PX4_QUAD_X, duration=6.0)
    path = W.write_tlog(fl, tmp_path / "px4.tlog", autopilot="px4")
    back = read_log(path)[0]
    _compare(fl, back, angle_tol=2e-6, u_tol=0.5e-3 / 0.6 + 1e-9, what=path.name)
    assert back.meta.layout.yaw_sign == PX4_QUAD_X.yaw_sign


def test_make_samples_script(tmp_path: Path) -> None:
    """logs/make_samples.py writes the three sample logs (short flight here), each below 1 MB."""
    import importlib.util as iu

    script = Path(__file__).resolve().parents[1] / "logs" / "make_samples.py"
    spec = iu.spec_from_file_location("make_samples", script)
    mod = iu.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    args = ["--out", str(tmp_path), "--rate", "50", "--duration", "6", "--check"]
    assert mod.main(args) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["sample_ardupilot.bin", "sample_ardupilot.tlog", "sample_px4.ulg"]
    assert all(0 < (tmp_path / nm).stat().st_size < mod.MAX_BYTES for nm in names)


def test_round_trip_reader_applies_thrust_curve(flight: Flight, tmp_path: Path) -> None:
    """With ArduPilot's default MOT_THST_EXPO = 0.65 only a reader that applies the thrust curve gets u back."""
    from quadflow.sources.logs import read_log

    path = W.write_dataflash(flight, tmp_path / "e.bin", params={"MOT_THST_EXPO": 0.65})
    back = read_log(path)[0]
    n = min(back.n, flight.n)
    assert np.abs(back.U[:n] - flight.U[:n]).max() < 1.5e-3


@pytest.mark.parametrize("fmt", ["tlog", "bin", "ulg"])
def test_identification_from_written_log(fmt: str, cosim_flight: Flight, tmp_path: Path) -> None:
    """End to end: the log, read back, still obeys the model's physics with Table 1. Equation-error least
    squares on it recovers the identifiable groups to 1 % (measured <= 0.17 %; the Flight itself gives <= 0.11 %),
    which a sign or motor-numbering error anywhere between writer and reader would break."""
    from quadflow.identify import lsq
    from quadflow.sources.logs import read_log

    fl = cosim_flight if fmt != "ulg" else cosim_flight.with_meta(layout=PX4_QUAD_X)
    path = tmp_path / f"id.{fmt}"
    {"tlog": W.write_tlog, "bin": W.write_dataflash, "ulg": W.write_ulog}[fmt](fl, path)
    res = lsq.fit(read_log(path)[0])
    rel = res.theta / TABLE1.groups() - 1.0
    assert np.all(np.abs(rel) < 0.01), f"{fmt}: relative group errors {rel}"


def test_dataflash_formats_match_a_real_arducopter_log(flight: Flight, tmp_path: Path, shared_logs: Path) -> None:
    """The FMT definitions written are ArduCopter 3.6's own (dataflash-sample-1.bin, a real 3.6.8 flight)."""
    from pymavlink import DFReader

    real = DFReader.DFReader_binary(str(shared_logs / "dataflash-sample-1.bin"))
    ours = DFReader.DFReader_binary(str(W.write_dataflash(flight, tmp_path / "f.bin")))
    real_fmt = {f.name: (f.format, f.columns) for f in real.formats.values()}
    our_fmt = {f.name: (f.format, f.columns) for f in ours.formats.values()}
    assert set(our_fmt) <= set(real_fmt)
    for name, fmt in our_fmt.items():
        assert fmt == real_fmt[name], name
