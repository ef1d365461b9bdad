"""Controller, missions, trajectory files and excitation (quadflow.control), flown on the Python plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from quadflow.control import (
    HOVER_STEPS,
    MISSIONS,
    PAPER,
    Controller,
    ControllerConfig,
    Excitation,
    Mission,
    get_mission,
    load_trajectory_csv,
    mission_names,
    random_quadrotor,
    wrap_angle,
)
from quadflow.errors import ConfigError
from quadflow.params import ARDUPILOT_QUAD_PLUS, ARDUPILOT_QUAD_X, PLUS_PAPER, PX4_QUAD_X, TABLE1, RotorLayout
from quadflow.sources.cosim import fly


@pytest.fixture(scope="module")
def paper_flight():
    return fly("paper", noise={})


def _tilt_deg(S: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.cos(S[:, 6]) * np.cos(S[:, 7]), -1, 1)))


# ---------------------------------------------------------------- the paper mission with Table 1


def test_paper_mission_tilt_and_commands(paper_flight):
    S, U = paper_flight.S, paper_flight.U
    assert paper_flight.n == 1500 and paper_flight.dt == pytest.approx(0.01)
    # tolerance: the paper's vehicle must stay under 30 deg tilt (we fly ~19 deg)
    assert _tilt_deg(S).max() < 30.0
    # commands strictly inside (0, 1) throughout (take-off included), with margin
    assert U.min() > 0.1 and U.max() < 0.95
    assert paper_flight.meta.extra["saturated_samples"] == 0


def test_paper_mission_tracks_reference(paper_flight):
    ref = PAPER.reference(paper_flight.n, paper_flight.dt)
    S = paper_flight.S
    err = np.abs(S[:, :3] - ref.pos)
    # stated tolerances: horizontal <= 0.25 m, vertical <= 0.05 m, yaw <= 3 deg (max over the flight)
    assert err[:, :2].max() < 0.25
    assert err[:, 2].max() < 0.05
    assert np.degrees(np.abs(S[:, 8] - ref.psi)).max() < 3.0
    # RMS horizontal error <= 0.1 m
    assert np.sqrt(np.mean(err[:, :2] ** 2)) < 0.1
    # ends in hover near the origin at 2 m
    assert np.allclose(S[-1, :3], [0.0, 0.0, 2.0], atol=0.1)


def test_paper_mission_excites_all_axes(paper_flight):
    S = paper_flight.S
    # yaw sweep to +-60 deg (reference), flown to within 3 deg
    assert np.degrees(S[:, 8].max()) > 57 and np.degrees(S[:, 8].min()) < -57
    # roll and pitch both move by more than 8 deg, body rates on all three axes
    assert np.degrees(np.ptp(S[:, 6])) > 16 and np.degrees(np.ptp(S[:, 7])) > 16
    assert np.all(np.std(S[:, 9:12], axis=0) > 0.1)
    # heave: vertical speed both ways after the climb
    vz = S[1150:, 5]
    assert vz.max() > 0.5 and vz.min() < -0.5


def test_reference_derivatives_consistent():
    """vel and acc of each built-in mission are the time derivatives of pos (central differences, 1e-3)."""
    dt = 1e-3
    for m in MISSIONS.values():
        if m.name == "hover_steps":
            continue  # steps: zero derivatives by construction
        r = m.reference(int(m.duration / dt), dt)
        dv = (r.pos[2:] - r.pos[:-2]) / (2 * dt)
        da = (r.vel[2:] - r.vel[:-2]) / (2 * dt)
        dpsi = (r.psi[2:] - r.psi[:-2]) / (2 * dt)
        assert np.abs(dv - r.vel[1:-1]).max() < 1e-3
        assert np.abs(da - r.acc[1:-1]).max() < 5e-3
        assert np.abs(dpsi - r.dpsi[1:-1]).max() < 1e-3


def test_hover_steps_flies():
    f = fly("hover_steps", noise={})
    S = f.S
    ref = HOVER_STEPS.reference(f.n, f.dt)
    # 1.9 s after each step: within 2 cm horizontally, 0.5 deg in yaw; z within 15 cm (the z integrator
    # overshoots a little after the 0.4 m z step at 6 s) and within 5 cm where z did not step
    for tk, ztol in ((3.9, 0.05), (5.9, 0.05), (7.9, 0.15), (9.9, 0.05)):
        k = int(round(tk / f.dt))
        assert np.all(np.abs(S[k, :2] - ref.pos[k, :2]) < 0.02), tk
        assert abs(S[k, 2] - ref.pos[k, 2]) < ztol, tk
        assert abs(math.degrees(S[k, 8] - ref.psi[k])) < 0.5, tk
    assert _tilt_deg(S).max() < 36.0  # the controller's tilt limit is 35 deg


# ---------------------------------------------------------------- trajectory files


def test_trajectory_csv_flies(tmp_path):
    p = tmp_path / "square.csv"
    p.write_text("# a square at 1.5 m\n"
                 "t,x,y,z,psi\n"
                 "0,0,0,0,0\n3,0,0,1.5,0\n6,1,0,1.5,0\n9,1,1,1.5,0.5\n12,0,1,1.5,0.5\n15,0,0,1.5,0\n")
    m = get_mission(str(p))
    assert m.name == "file:square.csv" and m.duration == 15.0
    f = fly(p, noise={})  # a Path works too
    assert f.meta.mission == "file:square.csv"
    S = f.S
    for tk, xyz in ((6.0, (1, 0, 1.5)), (9.0, (1, 1, 1.5)), (12.0, (0, 1, 1.5))):
        k = int(round(tk / f.dt))
        assert np.allclose(S[k, :3], xyz, atol=0.15), (tk, S[k, :3])
    assert _tilt_deg(S).max() < 30.0


def test_trajectory_csv_time_series_without_psi(tmp_path):
    t = np.arange(0, 8.0001, 0.1)
    z = 1.0 - np.cos(np.pi * t / 8.0) * 0.5 - 0.5
    p = tmp_path / "series.csv"
    p.write_text("t,z,x,y\n" + "\n".join(f"{a:.3f},{b:.6f},0,0" for a, b in zip(t, z)) + "\n")
    f = fly(p, noise={})
    assert f.n == 800
    ref = load_trajectory_csv(p).reference(f.n, f.dt)
    assert np.abs(f.S[:, 2] - ref.pos[:, 2]).max() < 0.05
    assert np.all(ref.psi == 0.0)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("t,x,y,q\n0,0,0,0\n1,0,0,1\n", "unknown column(s) ['q']"),
        ("t,x,y\n0,0,0\n1,0,0\n", "lacks column(s) ['z']"),
        ("t,x,y,z\n0,0,0,0\n1,0,abc,1\n", "line 3, column 'y': 'abc' is not a number"),
        ("t,x,y,z\n0,0,0,0\n1,0,nan,1\n", "line 3, column 'y'"),
        ("t,x,y,z\n0,0,0,0\n1,0,0\n", "line 3: 3 fields"),
        ("t,x,y,z\n0,0,0,0\n2,0,0,1\n2,0,0,1\n", "line 4, column 't'"),
        ("t,x,y,z\n0,0,0,0\n", "1 data row(s)"),
        ("# nothing\n", "empty"),
        ("t,x,x,z\n0,0,0,0\n1,0,0,1\n", "lacks column(s) ['y']"),
    ],
)
def test_trajectory_csv_errors_name_file_line_column(tmp_path, text, fragment):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        fly(str(p))
    msg = str(ei.value)
    assert str(p) in msg and fragment in msg, msg


def test_trajectory_csv_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        get_mission(str(tmp_path / "nope.csv"))


def test_unknown_mission_lists_valid_names():
    with pytest.raises(ConfigError) as ei:
        get_mission("figure8")
    msg = str(ei.value)
    assert "'figure8'" in msg and "paper" in msg and "hover_steps" in msg
    assert mission_names() == ["hover_steps", "paper"]
    with pytest.raises(ConfigError):
        get_mission(3)  # type: ignore[arg-type]


def test_nan_in_mission_reference_is_rejected():
    bad = Mission("nan_mission", 2.0, "bad", lambda t: tuple((t * np.nan, t * 0, t * 0) for _ in range(4)))
    with pytest.raises(ConfigError, match="nan_mission"):
        fly(bad)


# ---------------------------------------------------------------- controller


def test_controller_config_is_frozen_and_validated():
    cfg = ControllerConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.damping = 0.5  # type: ignore[misc]
    with pytest.raises(ConfigError, match="damping"):
        ControllerConfig(damping=-1.0)
    with pytest.raises(ConfigError, match="max_tilt"):
        ControllerConfig(max_tilt=2.0)
    with pytest.raises(ConfigError, match="unknown controller setting"):
        ControllerConfig.from_dict({"dampin": 0.7})
    assert ControllerConfig.from_dict({"damping": 0.7}).damping == 0.7


def test_controller_per_step_returns_plain_floats_in_range():
    c = Controller(TABLE1, PLUS_PAPER, dt=0.01)
    s = [0.0] * 12
    r = (0.0, 0.0, 1.0) + (0.0,) * 9
    u = c.command(s, r)
    assert len(u) == 4 and all(type(v) is float for v in u)
    assert all(0.0 <= v <= 1.0 for v in u)
    # at rest on the reference: hover command sqrt(m g / (4 b))
    c.reset()
    u0 = c.command(s, (0.0,) * 12)
    assert np.allclose(u0, math.sqrt(0.65 * 9.81 / (4 * 3.5)), atol=1e-12)


def test_controller_rejects_unflyable_vehicle_and_layout():
    with pytest.raises(ConfigError, match="cannot hover"):
        Controller(TABLE1.replace(b=1.0), PLUS_PAPER)  # thrust-to-weight 0.63
    flat = RotorLayout("flat", xy=((1, 0), (1, 0), (-1, 0), (-1, 0)), yaw_sign=(1, -1, 1, -1))
    with pytest.raises(ConfigError, match="singular"):
        Controller(TABLE1, flat)
    with pytest.raises(ConfigError, match="dt"):
        Controller(TABLE1, PLUS_PAPER, dt=0.0)


def test_controller_tolerates_wrong_nominal_parameters():
    """The controller flies on its own guess (up to ~20 % off, incl. 26 % thrust error)."""
    nom = TABLE1.replace(m=0.75, Jx=0.025, Jy=0.029, Jz=0.04, b=3.2, k=0.07)
    f = fly("paper", noise={}, controller_params=ControllerConfig(nominal=nom))
    ref = PAPER.reference(f.n, f.dt)
    assert _tilt_deg(f.S).max() < 30.0
    # the z integrator absorbs the thrust error after the take-off: within 0.1 m from 5 s on
    assert np.abs(f.S[500:, :3] - ref.pos[500:]).max() < 0.25
    assert np.abs(f.S[500:, 2] - ref.pos[500:, 2]).max() < 0.1


@pytest.mark.parametrize("layout", [PX4_QUAD_X, ARDUPILOT_QUAD_X, ARDUPILOT_QUAD_PLUS])
def test_other_layouts_fly_paper_mission(layout):
    f = fly("paper", layout=layout, noise={})
    ref = PAPER.reference(f.n, f.dt)
    assert _tilt_deg(f.S).max() < 30.0
    assert 0.0 < f.U.min() and f.U.max() < 1.0
    assert np.abs(f.S[:, :3] - ref.pos).max() < 0.25


def test_custom_layouts_fly_paper_mission():
    """Any invertible layout: a wide X, an off-centre CG (unequal hover commands), reversed spin directions."""
    layouts = [
        RotorLayout("wide_x", xy=((0.6, -0.8), (-0.6, 0.8), (0.6, 0.8), (-0.6, -0.8)), yaw_sign=(-1, -1, 1, 1)),
        RotorLayout("offset_cg", xy=((0.8, -0.7), (-0.6, 0.7), (0.8, 0.7), (-0.6, -0.7)), yaw_sign=(-1, -1, 1, 1)),
        RotorLayout("plus_reversed", xy=((1, 0), (0, 1), (-1, 0), (0, -1)), yaw_sign=(-1, 1, -1, 1)),
    ]
    for lay in layouts:
        f = fly("paper", layout=lay, noise={})
        ref = PAPER.reference(f.n, f.dt)
        assert _tilt_deg(f.S).max() < 30.0, lay.name
        assert 0.0 < f.U.min() and f.U.max() < 1.0, lay.name
        assert np.abs(f.S[:, :3] - ref.pos).max() < 0.25, lay.name
    # the off-centre CG hovers on unequal commands: front rotors (xhat 0.8) carry less than rear (0.6)
    u0 = fly("paper", layout=layouts[1], noise={}, duration=0.1).U[0]
    assert u0[0] < u0[1] and u0[0] == pytest.approx(u0[2]) and u0[1] == pytest.approx(u0[3])


def test_random_plausible_quadrotors_fly_paper_mission():
    rng = np.random.default_rng(2024)
    layouts = [PLUS_PAPER, PX4_QUAD_X, ARDUPILOT_QUAD_X, ARDUPILOT_QUAD_PLUS, PX4_QUAD_X]
    for i in range(5):
        p = random_quadrotor(rng)
        tw = 4 * p.b / (p.m * 9.81)
        assert 0.3 <= p.m <= 2.0 and 0.1 <= p.d <= 0.3 and 1.8 <= tw <= 3.0
        f = fly("paper", params=p, layout=layouts[i], noise={})
        ref = PAPER.reference(f.n, f.dt)
        S = f.S
        assert np.all(np.isfinite(S))
        # no crash: tilt below the 35 deg limit + margin, within 0.5 m of the reference, ends near the end point
        assert _tilt_deg(S).max() < 40.0, (i, p)
        assert np.abs(S[:, :3] - ref.pos).max() < 0.5, (i, p)
        assert np.allclose(S[-1, :3], [0, 0, 2], atol=0.2), (i, p)
        # and without saturating a rotor (yaw is given up first; 0/40 saturate in a wider sweep)
        assert 0.0 < f.U.min() and f.U.max() < 1.0, (i, p)


def test_random_quadrotor_needs_generator():
    with pytest.raises(ConfigError, match="Generator"):
        random_quadrotor(1)  # type: ignore[arg-type]


def test_wrap_angle():
    assert wrap_angle(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)
    assert wrap_angle(-0.2) == pytest.approx(-0.2)


# ---------------------------------------------------------------- excitation


def test_excitation_signal_rms_band_and_seed():
    for kind in ("multisine", "noise"):
        e = Excitation(kind=kind, amplitude=0.03, f_min=1.0, f_max=5.0, t_start=0.0, seed=3)
        sig = e.signal(2000, 0.01)
        assert sig.shape == (2000, 4)
        # RMS = amplitude over the part after the 0.5 s ramp (within 3 %)
        assert np.allclose(np.sqrt(np.mean(sig[50:] ** 2, axis=0)), 0.03, rtol=0.03)
        # power outside the band is small (< 5 % of the total)
        spec = np.abs(np.fft.rfft(sig[50:], axis=0)) ** 2
        fr = np.fft.rfftfreq(1950, 0.01)
        out = spec[(fr < 0.7) | (fr > 6.0)].sum() / spec.sum()
        assert out < 0.05, (kind, out)
        assert np.array_equal(sig, e.signal(2000, 0.01))
        assert not np.allclose(sig, Excitation(kind=kind, amplitude=0.03, f_min=1.0, f_max=5.0, t_start=0.0,
                                               seed=4).signal(2000, 0.01))
    with pytest.raises(ConfigError, match="Nyquist"):
        Excitation(f_max=60.0).signal(100, 0.01)
    with pytest.raises(ConfigError, match="kind"):
        Excitation(kind="chirp")
    with pytest.raises(ConfigError, match="f_min"):
        Excitation(f_min=5.0, f_max=1.0)


def test_paper_mission_with_excitation_stays_safe():
    f = fly("paper", noise={}, excitation=Excitation(amplitude=0.02))
    base = fly("paper", noise={})
    assert _tilt_deg(f.S).max() < 30.0
    assert 0.0 < f.U.min() and f.U.max() < 1.0
    # the excitation reaches the commands (RMS change >= half its 0.02 RMS; feedback takes part of it back)
    assert np.sqrt(np.mean((f.U - base.U) ** 2)) > 0.01
    # and adds high-frequency roll/pitch content (std of the rate increments grows by > 10 %)
    inc = np.std(np.diff(f.S[:, 9:11], axis=0), axis=0) / np.std(np.diff(base.S[:, 9:11], axis=0), axis=0)
    assert np.all(inc > 1.1), inc
    assert f.meta.extra["excitation"]["amplitude"] == 0.02
