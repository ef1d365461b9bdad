"""The co-simulation master (quadflow.sources.cosim): Flight layout, noise, seeds, plant protocol, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadflow.control import Excitation
from quadflow.errors import ConfigError, QuadflowError
from quadflow.flight import Flight
from quadflow.model import STATE_NAMES, QuadModel
from quadflow.params import PX4_QUAD_X, TABLE1
from quadflow.sources.cosim import DEFAULT_NOISE, PythonPlant, fly, simulate_to_file


@pytest.fixture(scope="module")
def flight() -> Flight:
    return fly("paper", seed=7)


def test_flight_layout_and_alignment(flight):
    assert flight.n == 1500
    np.testing.assert_array_equal(flight.t, np.arange(1500) * 0.01)
    assert flight.U.shape == (1500, 4) and flight.S.shape == (1500, 12)
    # row k of the states is the state at t_k *before* u[k]: replaying u through the model from s_0 gives
    # states[k] exactly (same RK4 lines), so the alignment is the one Flight documents
    theta = TABLE1.groups()
    replay = QuadModel().simulate(flight.S[0], flight.U[:-1], 0.01, theta)
    np.testing.assert_allclose(replay, flight.S, rtol=0, atol=1e-12)
    assert np.allclose(flight.S[0], 0.0)  # the paper mission starts at rest at the origin


def test_flight_meta(flight):
    m = flight.meta
    assert m.source_kind == "python_model"
    assert m.true_params == TABLE1
    assert dict(m.known_params) == {}
    assert dict(m.noise) == DEFAULT_NOISE and m.noise_estimated is False
    assert m.mission == "paper" and m.sample_rate == pytest.approx(100.0)
    assert m.layout.name == "plus" and m.input_kind == "normalized" and m.state_source == "truth"
    assert "m=0.65" in m.vehicle
    assert list(flight.measurements.columns) == ["x", "y", "z", "phi", "theta", "psi"]
    assert m.extra["saturated_samples"] == 0 and m.extra["max_tilt_deg"] < 30.0
    assert m.extra["excitation"] is None


def test_noise_statistics_match_sigma(flight):
    """Residuals measurement - truth: sample std within 10 % of sigma (N = 1500: the std of the sample std is
    ~1.8 %, so 10 % is > 5 sigma), mean within 4 sigma / sqrt(N), channels uncorrelated (|r| < 0.1)."""
    res = []
    for ch, sd in DEFAULT_NOISE.items():
        r = flight.measurements[ch].to_numpy() - flight.states[ch].to_numpy()
        assert abs(r.std(ddof=1) / sd - 1.0) < 0.10, ch
        assert abs(r.mean()) < 4 * sd / math.sqrt(flight.n), ch
        res.append(r / sd)
    c = np.corrcoef(np.array(res))
    assert np.abs(c - np.eye(len(res))).max() < 0.1


def test_gyro_and_custom_noise_channels():
    noise = {"x": 0.02, "psi": 0.0, "w1": 0.005, "w2": 0.005, "w3": 0.005}
    f = fly("hover_steps", noise=noise, seed=1, duration=5.0)
    assert f.n == 500
    assert list(f.measurements.columns) == ["x", "psi", "w1", "w2", "w3"]
    assert f.meta.units["w1"] == "rad/s"
    np.testing.assert_array_equal(f.measurements["psi"].to_numpy(), f.states["psi"].to_numpy())  # sigma 0
    r = f.measurements["w2"].to_numpy() - f.states["w2"].to_numpy()
    assert abs(r.std(ddof=1) / 0.005 - 1) < 0.15  # N = 500: std of the sample std ~3.2 %
    assert fly("hover_steps", noise={}, duration=1.0).measurements.shape[1] == 0


def test_seed_reproducibility():
    a = fly("paper", seed=3, duration=3.0)
    b = fly("paper", seed=3, duration=3.0)
    c = fly("paper", seed=4, duration=3.0)
    pd_equal = a.measurements.equals(b.measurements) and a.states.equals(b.states) and a.inputs.equals(b.inputs)
    assert pd_equal
    # a different seed changes the noise, never the flown trajectory
    assert a.states.equals(c.states) and a.inputs.equals(c.inputs)
    assert not np.allclose(a.measurements.to_numpy(), c.measurements.to_numpy())
    # a Generator is accepted and consumed
    g = np.random.default_rng(3)
    d = fly("paper", seed=g, duration=3.0)
    assert d.measurements.equals(a.measurements)
    e = fly("paper", seed=g, duration=3.0)
    assert not e.measurements.equals(a.measurements)


def test_duration_dt_and_s0():
    f = fly("paper", dt=0.005, duration=2.0, noise={})
    assert f.n == 400 and f.meta.sample_rate == pytest.approx(200.0)
    s0 = [0.1, -0.2, 0.5, 0, 0, 0, 0.05, -0.05, 0.3, 0, 0, 0]
    g = fly("hover_steps", s0=s0, duration=1.95, noise={})
    np.testing.assert_allclose(g.S[0], s0)
    assert np.allclose(g.S[-1, :3], [0, 0, 1], atol=0.1)  # recovers onto the hover point before the 2 s step


def test_layout_and_controller_settings_reach_meta():
    f = fly("paper", layout=PX4_QUAD_X, duration=2.0, controller_params={"damping": 0.9},
            excitation=Excitation(amplitude=0.01))
    assert f.meta.layout == PX4_QUAD_X
    assert f.meta.extra["controller"]["damping"] == 0.9
    assert f.meta.extra["excitation"]["amplitude"] == 0.01


def test_save_roundtrip(tmp_path):
    p = simulate_to_file(tmp_path / "f.npz", "hover_steps", duration=2.0, seed=5)
    g = Flight.load(p)
    assert g.meta.mission == "hover_steps" and g.n == 200
    np.testing.assert_array_equal(g.S, fly("hover_steps", duration=2.0, seed=5).S)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.01}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"duration": -1.0}, "duration"),
        ({"duration": 0.01}, "duration"),
        ({"noise": {"q": 0.1}}, "unknown channel 'q'"),
        ({"noise": {"x": -0.1}}, "noise['x']"),
        ({"noise": {"x": float("nan")}}, "noise['x']"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"s0": [0.0] * 11}, "s0"),
        ({"s0": [float("nan")] * 12}, "s0"),
        ({"controller_params": {"gain": 1}}, "unknown controller setting"),
        ({"controller_params": 3}, "controller_params"),
        ({"excitation": "multisine"}, "excitation"),
        ({"params": {"mass": 1}}, "unknown parameter"),
        ({"params": 3}, "params"),
        ({"plant": object()}, "plant"),
    ],
)
def test_bad_arguments_raise_config_error(kwargs, fragment):
    with pytest.raises(ConfigError) as ei:
        fly("paper", **kwargs)
    assert fragment in str(ei.value), str(ei.value)


def test_unknown_mission_is_config_error():
    with pytest.raises(ConfigError, match="valid missions"):
        fly("loop_the_loop")


class _RecordingPlant:
    """A plant that follows the protocol and records its calls (wraps PythonPlant)."""

    source_kind = "python_model"

    def __init__(self, fail_at: int | None = None) -> None:
        self.inner = PythonPlant()
        self.calls: list[str] = []
        self.fail_at = fail_at
        self.n = 0

    def reset(self, s0, params, layout):
        self.calls.append("reset")
        self.inner.reset(s0, params, layout)

    def step(self, u, dt):
        assert len(u) == 4 and dt == 0.01
        self.n += 1
        s = self.inner.step(u, dt)
        if self.fail_at is not None and self.n >= self.fail_at:
            s[2] = float("nan")
        return s

    def close(self):
        self.calls.append("close")


def test_plant_protocol_calls():
    p = _RecordingPlant()
    f = fly("paper", plant=p, duration=1.0)
    assert p.calls == ["reset"] and p.n == 100  # a plant passed in is not closed by fly()
    np.testing.assert_array_equal(f.S, fly("paper", duration=1.0).S)


def test_diverging_plant_raises():
    p = _RecordingPlant(fail_at=10)
    with pytest.raises(QuadflowError, match=r"diverged at t=0\.1000 s"):
        fly("paper", plant=p, duration=1.0)


def test_python_plant_validates():
    pl = PythonPlant()
    with pytest.raises(QuadflowError, match="before reset"):
        pl.step([0.5] * 4, 0.01)
    with pytest.raises(ConfigError, match="s0"):
        pl.reset([0.0] * 3, TABLE1, PX4_QUAD_X)
    with pytest.raises(ConfigError, match="substeps"):
        PythonPlant(substeps=0)
    with pytest.raises(ConfigError, match="max_step"):
        PythonPlant(max_step=0.0)
    # max_step=0.0025 at dt=0.01 -> exactly 4 substeps (the FMU's rounding rule)
    a, b = PythonPlant(max_step=0.0025), PythonPlant(substeps=4)
    for pl in (a, b):
        pl.reset([0.0] * 12, TABLE1, PX4_QUAD_X)
    assert a.step([0.7, 0.6, 0.65, 0.7], 0.01) == b.step([0.7, 0.6, 0.65, 0.7], 0.01)
    with PythonPlant(substeps=2) as p2:
        p2.reset([0.0] * 12, TABLE1, PX4_QUAD_X)
        s = p2.step([0.6] * 4, 0.01)
        assert len(s) == 12 and all(type(v) is float for v in s)


@pytest.mark.parametrize("bad", STATE_NAMES)
def test_divergence_in_any_state_is_caught(bad: str):
    """A plant whose state `bad` (any of the 12, velocities included) turns NaN stops the co-simulation."""

    class Diverging(PythonPlant):
        k = 0

        def step(self, u, dt):
            s = list(super().step(u, dt))
            self.k += 1
            if self.k == 5:
                s[STATE_NAMES.index(bad)] = math.nan
            return s

    with pytest.raises(QuadflowError, match="diverged at t=0.0500 s"):
        fly("hover_steps", plant=Diverging(), duration=0.5)


# ---------------------------------------------------------------- FMU plant


def test_fmu_plant_matches_python_plant():
    """Closed loop on the FMU equals closed loop on the Python model to 1e-9 (states and commands) with the same
    integrator: the FMU with one RK4 substep per 0.01 s step vs PythonPlant(); the FMU's default 1 ms substeps vs
    PythonPlant(max_step=0.001)."""
    from quadflow.sources import fmu

    path = fmu.build_fmu()
    with fmu.FmuPlant(path, start_values={"step_size": 0.01}) as plant:
        a = fly("paper", plant=plant, seed=1)
        a2 = fly("paper", plant=plant, seed=1)  # a plant can be reset and flown again
    b = fly("paper", seed=1)
    assert a.meta.source_kind == "fmu" and a.meta.source_file.endswith(".fmu")
    np.testing.assert_allclose(a.S, b.S, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.S, a2.S)
    # same seed: same noise draw on (nearly) the same truth
    np.testing.assert_allclose(a.measurements.to_numpy(), b.measurements.to_numpy(), rtol=0, atol=1e-9)
    with fmu.FmuPlant(path) as plant:
        c = fly("paper", plant=plant, duration=4.0)
    d = fly("paper", plant=PythonPlant(max_step=0.001), duration=4.0)
    np.testing.assert_allclose(c.S, d.S, rtol=0, atol=1e-9)
    # and the integrators differ by far less than the measurement noise (1 substep vs 10)
    assert np.abs(c.S - b.S[:400]).max() < 1e-6


def test_state_names_used_for_noise():
    # every state name is a valid noise channel
    f = fly("hover_steps", noise={n: 0.001 for n in STATE_NAMES}, duration=0.5)
    assert list(f.measurements.columns) == list(STATE_NAMES)
