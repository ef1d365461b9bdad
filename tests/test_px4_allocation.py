"""PX4 control allocation (issue 10): the effectiveness matrix from CA_ROTOR*, its normalised pseudo-inverse, the
reconstruction of the motor commands from the torque/thrust set-points checked on actuator_motors, and the
rotational estimator on a simulated PX4 ULog at realistic rates (set-points 50 Hz, actuator_motors 10 Hz,
sensor_combined 200 Hz)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadflow.autopilots.px4 import px4_allocation, px4_quad_mix, px4_setpoints_from_thrust
from quadflow.control import Excitation
from quadflow.errors import ConfigError
from quadflow.identify import fit
from quadflow.identify.mixer import MIN_R2, reconstruct_px4
from quadflow.params import PX4_QUAD_X
from quadflow.sources.cosim import PythonPlant, fly
from quadflow.sources.logs import read_log
from quadflow.writers import write_ulog

DT = 0.005
RATES = {"actuator_motors": 10, "actuator_outputs": 10, "vehicle_torque_setpoint": 50, "vehicle_thrust_setpoint": 50,
         "vehicle_angular_velocity": 50, "vehicle_attitude": 50, "vehicle_local_position": 10, "sensor_combined": 200}
# PX4's quad X airframe (4001) geometry: rotor 0 front right CCW, 1 rear left CCW, 2 front left CW, 3 rear right CW
CA_4001 = {f"CA_ROTOR{i}_{k}": v for i, (x, y, km) in
           enumerate(((0.15, 0.15, 0.05), (-0.15, -0.15, 0.05), (0.15, -0.15, -0.05), (-0.15, 0.15, -0.05)))
           for k, v in (("PX", x), ("PY", y), ("KM", km))}


def test_quad_x_allocation_is_px4s_normalised_mixer():
    """PX4's normalisation gives the familiar quad X mixer (roll/pitch 0.707, yaw 1, thrust 1) whatever the arm
    length: from the layout and from the 4001 airframe's CA_ROTOR* (0.15 m) alike; the writers' inverse is exact."""
    s = 1 / math.sqrt(2)
    want = np.array([[-s, s, 1, 1], [s, -s, 1, 1], [s, s, -1, 1], [-s, -s, -1, 1]])
    m_layout, src = px4_allocation({}, PX4_QUAD_X)
    assert "layout" in src
    m_params, src = px4_allocation(CA_4001, None)
    assert "CA_ROTOR" in src
    for m in (m_layout, m_params):
        np.testing.assert_allclose(px4_quad_mix(m), want, atol=1e-9)
        assert np.all(m[:, 3:5] == 0)  # no lateral thrust from vertical rotors
    # an asymmetric frame: roll and pitch share one scale (the larger), so the pitch column is no longer 0.707
    p = {**CA_4001, "CA_ROTOR0_PY": 0.25, "CA_ROTOR3_PY": 0.25}
    mq = px4_quad_mix(px4_allocation(p, None)[0])
    assert np.max(np.abs(mq[:, 0])) < 0.7 and np.max(mq[:, 2]) == pytest.approx(1.0)
    T = np.random.default_rng(0).uniform(0.2, 0.8, (50, 4))
    np.testing.assert_allclose(px4_setpoints_from_thrust(m_params, T) @ px4_quad_mix(m_params).T, T, atol=1e-12)


def test_saturated_samples_are_left_out():
    """Where the nominal allocation leaves [0, 1], PX4 desaturates: those motor samples do not enter the fit (here
    the logged motors are clipped; with them kept R^2 would drop)."""
    mix = px4_quad_mix(px4_allocation({}, PX4_QUAD_X)[0])
    t_sp = np.arange(2000) * 0.02
    frd = np.column_stack([0.08 * np.sin(2.1 * t_sp), 0.08 * np.sin(1.3 * t_sp + 1), 0.05 * np.sin(0.7 * t_sp),
                           0.6 + 0.35 * np.sin(0.11 * t_sp)])
    T = frd @ mix.T
    assert np.any(T > 1)
    t_mot = t_sp[::5]
    T_mot = np.clip(T[::5], 0.0, 1.0)  # saturated motors at the limit (a stand-in for desaturation)
    flu = frd * np.array([1, -1, -1, 1])
    rec = reconstruct_px4(t_sp, flu, t_mot, T_mot, PX4_QUAD_X, mix)
    info = rec.info
    assert info["saturated_excluded"] > 0 and info["checked_at"] + info["saturated_excluded"] == t_mot.size
    assert min(info["r2"]) > 0.999999 and np.allclose(info["gain_over_nominal"], 1, atol=1e-6)
    assert info["thrust_gain_over_nominal"] == pytest.approx(1, abs=1e-6) and rec.usable


def test_writer_rejects_unknown_topic_rate(tmp_path):
    fl = fly("hover_steps", layout=PX4_QUAD_X, dt=0.02, duration=2.0, seed=0)
    with pytest.raises(ConfigError, match="message_rates"):
        write_ulog(fl, tmp_path / "a.ulg", message_rates={"vehicle_gps_position": 5})


def _sim(tmp_path, seed: int, lag: float, steps: int, params: dict | None) -> tuple[np.ndarray, object]:
    fl = fly("paper", plant=PythonPlant(motor_lag=lag, delay_steps=steps), layout=PX4_QUAD_X, dt=DT, duration=40.0,
             noise={"w1": 0.02, "w2": 0.02, "w3": 0.02}, seed=seed,
             excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=seed))
    p = tmp_path / f"px4_{seed}.ulg"
    write_ulog(fl, p, values="measured", message_rates=RATES, params=params)
    return fl.meta.true_params.groups(), read_log(p, min_segment=5)[0]


@pytest.mark.parametrize("seed, lag, steps, params, gyro",
                         [(1, 0.03, 5, None, "auto"), (2, 0.045, 4, CA_4001, "rates")])
def test_simulated_px4_log_uses_the_allocation(tmp_path, seed, lag, steps, params, gyro):
    """A simulated PX4 ULog at realistic rates: the set-points (50 Hz) through the allocation reproduce
    actuator_motors (10 Hz) and are used; d·b/Jx, d·b/Jy within 5 %, k/Jz within 10 %."""
    truth, f = _sim(tmp_path, seed, lag, steps, params)
    assert round(f.streams["mixer"].median_rate()) == 50 and round(f.streams["motors"].median_rate()) == 10
    geometry = f.meta.extra["px4_allocation"]["geometry"]
    assert geometry.startswith("CA_ROTOR") == (params is not None), geometry
    assert f.meta.extra["px4_allocation"]["from_layout"] == (params is None)  # then rebuilt from meta.layout
    r = fit(f, "rotation", config={"gyro": gyro})
    d = r.diagnostics
    mc = d["mixer_check"]
    assert mc["autopilot"] == "PX4" and mc["used"] and min(mc["r2"]) >= MIN_R2, mc
    assert min(mc["r2"]) > 0.9999 and np.allclose(mc["gain_over_nominal"], 1, atol=1e-4), mc  # float32 only
    assert d["command_source"].startswith("mixer (vehicle_torque_setpoint")
    for i, g, tol in ((1, "db_over_Jx", 0.05), (2, "db_over_Jy", 0.05), (3, "k_over_Jz", 0.10)):
        e = r.groups[g]
        assert abs(e.value / truth[i] - 1) < tol, (g, e.value, truth[i])
