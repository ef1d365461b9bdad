"""Closed-loop bias of the rotational estimator (issue 10 item 4): a simulated flight with turbulence torques.

The controller fights band-limited random body torques, so its commands correlate with the equation error and
least squares is biased low. The test checks that the bias is real (against the truth, after the fit), that the
Durbin-Wu-Hausman test on the logged rate set-points (RATE.RDes/PDes/YDes) detects the feedback, and that the
groups are then not called identified; and that an exogenous but weak instrument (the injected excitation) is
reported with its first-stage F and gates the group.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from quadflow.control import Excitation
from quadflow.flight import Stream
from quadflow.identify import fit
from quadflow.identify.base import EstimateStatus
from quadflow.params import ARDUPILOT_QUAD_X
from quadflow.sources.cosim import PythonPlant, fly
from quadflow.sources.logs import read_log
from quadflow.writers import write_dataflash
from quadflow.writers.common import DEFAULT_BOOT_TIME_S

DT = 0.005


class TurbulentPlant(PythonPlant):
    """PythonPlant plus band-limited (0.3-5 Hz) Gaussian body angular accelerations ``rms`` [rad/s^2] per axis,
    added to the body rates after each step (a turbulence torque / J)."""

    def __init__(self, rms, seed, duration, **kw):
        super().__init__(**kw)
        n = int(round(duration / DT)) + 10
        sos = signal.butter(2, (0.3, 5.0), btype="bandpass", fs=1.0 / DT, output="sos")
        a = signal.sosfiltfilt(sos, np.random.default_rng(seed).standard_normal((n, 3)), axis=0)
        self._a = a / a.std(axis=0) * np.asarray(rms, dtype=float)
        self._k = 0

    def reset(self, *args, **kw):
        self._k = 0
        return super().reset(*args, **kw)

    def step(self, u, dt):
        super().step(u, dt)
        self._s = self._s.copy()
        self._s[9:12] += self._a[min(self._k, len(self._a) - 1)] * dt
        self._k += 1
        return self._s.tolist()


@pytest.fixture(scope="module")
def disturbed(tmp_path_factory):
    exc = Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=1)
    fl = fly("paper", plant=TurbulentPlant((2.0, 2.0, 0.33), 1, 40.0, motor_lag=0.03, delay_steps=4),
             layout=ARDUPILOT_QUAD_X, dt=DT, duration=40.0, noise={"w1": 0.02, "w2": 0.02, "w3": 0.02}, seed=1,
             excitation=exc)
    p = tmp_path_factory.mktemp("iv") / "turb.bin"
    write_dataflash(fl, p, values="measured", message_rates={"RCOU": 50, "RATE": 50, "ATT": 50, "IMU": 200,
                                                             "XKF1": 10, "POS": 10, "CTUN": 10})
    f = read_log(p, min_segment=5)[0]
    # the injected excitation as roll/pitch/yaw lever sums, at the log's times (as a SID-mode log records it)
    E = exc.signal(fl.n, DT) @ ARDUPILOT_QUAD_X.mixer_matrix().T
    st = f.streams
    t = st["rate_sp"].t
    ts = t + f.meta.segment[0] - DEFAULT_BOOT_TIME_S  # simulation time of the log samples
    st["excitation"] = Stream(t, np.column_stack([np.interp(ts, fl.t, E[:, j]) for j in (1, 2, 3)]),
                              ("roll", "pitch", "yaw"), "1", "injected excitation")
    f = f.with_streams(st)
    return fl, f, E


def test_rate_setpoints_written_and_read(disturbed):
    fl, f, _ = disturbed
    sp = f.streams["rate_sp"]
    assert sp.unit == "rad/s" and round(sp.median_rate()) == 50
    # written as RATE.RDes/PDes/YDes (FRD deg/s float) and read back into FLU rad/s: the controller's own values
    src = fl.streams["rate_sp"]
    ts = sp.t + f.meta.segment[0] - DEFAULT_BOOT_TIME_S
    want = np.column_stack([np.interp(ts, src.t, src.v[:, j]) for j in range(3)])
    np.testing.assert_allclose(sp.v, want, atol=1e-5 + 1e-5 * np.abs(want).max())


def test_feedback_detected_and_groups_withheld(disturbed):
    fl, f, _ = disturbed
    truth = fl.meta.true_params.groups()
    r = fit(f, "rotation", config={"gyro": "rates", "estimator": "auto"})
    iv = r.diagnostics["iv"]
    assert iv["used"] and "rate set-points" in iv["instruments"]
    for i, (ax, g) in enumerate((("roll", "db_over_Jx"), ("pitch", "db_over_Jy")), start=1):
        o = iv["ols"][ax]
        # least squares is measurably biased (scored against the truth after the fit)
        assert o["value"] / truth[i] - 1 < -0.08 and (truth[i] - o["value"]) > 3 * o["std"], (ax, o, truth[i])
        a = iv["axes"][ax]
        assert a["strong"] and abs(a["dwh_t"]) >= 1.96, a
        e = r.groups[g]
        assert e.status == EstimateStatus.UNRELIABLE and "Durbin-Wu-Hausman" in e.note, (g, e)


def test_weak_exogenous_instrument_gated(disturbed):
    fl, f, _ = disturbed
    truth = fl.meta.true_params.groups()
    r = fit(f, "rotation", config={"gyro": "rates", "estimator": "iv", "instruments": "stream:excitation"})
    iv = r.diagnostics["iv"]
    assert iv["used"] and "excitation" in iv["instruments"]
    for i, (ax, g) in enumerate((("roll", "db_over_Jx"), ("pitch", "db_over_Jy")), start=1):
        a = iv["axes"][ax]
        e = r.groups[g]
        assert e.value == pytest.approx(a["value"])
        # the 2 % excitation is a small share of the commands (first stage F 4-8 here): weak instruments, whose
        # 2SLS is biased toward least squares (-27/-30 %) -- the gate must say so, with the number
        assert not a["strong"] and a["first_stage_F"] < 10, a
        assert e.status == EstimateStatus.UNRELIABLE and "first-stage F" in e.note, (g, e)
        assert e.value < truth[i]  # (scored after the fit) the weak-instrument bias is toward OLS, i.e. low
