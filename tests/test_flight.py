"""Flight: validation, save/load round trip, no code execution on load."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pandas as pd
import pytest

from quadflow.errors import FlightError
from quadflow.flight import Flight, FlightMeta
from quadflow.model import STATE_NAMES, QuadModel
from quadflow.params import ARDUPILOT_QUAD_X, TABLE1


def make_flight(n: int = 200, **meta) -> Flight:
    model = QuadModel(layout=ARDUPILOT_QUAD_X)
    th = TABLE1.groups()
    uh = model.hover_command(th)
    t = np.arange(n) * 0.01
    U = uh + 0.01 * np.column_stack([np.sin(3 * t), np.cos(2 * t), -np.sin(t), np.cos(5 * t)])
    s0 = np.zeros(12)
    s0[2] = 2.0
    S = model.simulate(s0, U[:-1], 0.01, th)
    rng = np.random.default_rng(0)
    meas = {c: S[:, i] + rng.normal(0, 0.01, n) for i, c in enumerate(["x", "y", "z"])}
    meas["battery_voltage"] = np.full(n, 15.2)
    m = FlightMeta(source_kind="python_model", layout=ARDUPILOT_QUAD_X, true_params=TABLE1,
                   noise={"x": 0.01, "y": 0.01, "z": 0.01}, units={"battery_voltage": "V"},
                   known_params={"m": 0.65}, segment=(10.0, 11.99), mission="test", notes=("a note",),
                   references={"MOT_THST_HOVER": 0.5}, thrust_curve={"kind": "quadratic"}, gaps=((0.5, 0.6),),
                   extra={"k": [1, 2]})
    from dataclasses import replace

    return Flight(t, U, S, meas, replace(m, **meta))


def test_basic_accessors():
    f = make_flight()
    assert f.n == 200 and f.dt == pytest.approx(0.01) and f.meta.sample_rate == pytest.approx(100.0)
    assert f.U.shape == (200, 4) and f.S.shape == (200, 12)
    assert f.meta.units["x"] == "m" and f.meta.units["u1"] == "1" and f.meta.units["battery_voltage"] == "V"
    # a simulation's states are its truth: never observations; only measured channels are
    assert f.observed_channels() == ("x", "y", "z")
    Y, sig = f.observations(["x"])
    np.testing.assert_array_equal(Y[:, 0], f.measurements["x"].to_numpy())
    np.testing.assert_array_equal(sig, [0.01])
    with pytest.raises(FlightError, match="truth, not data"):
        f.observations(["x", "phi"])
    # a log's states are the autopilot's estimate: those are data
    g = make_flight(state_source="autopilot_estimate")
    Y, sig = g.observations(["x", "phi"])  # x measured, phi from the autopilot's estimate
    np.testing.assert_array_equal(Y[:, 0], g.measurements["x"].to_numpy())
    np.testing.assert_array_equal(Y[:, 1], g.S[:, 6])
    np.testing.assert_array_equal(sig, [0.01, 0.0])
    assert g.observed_channels() == tuple(STATE_NAMES)


def test_save_load_roundtrip_keeps_everything(tmp_path):
    f = make_flight()
    p = f.save(tmp_path / "dir with space" / "a.flight.npz")
    g = Flight.load(p)
    assert g.meta == f.meta
    np.testing.assert_array_equal(g.t, f.t)
    np.testing.assert_array_equal(g.U, f.U)
    np.testing.assert_array_equal(g.S, f.S)
    pd.testing.assert_frame_equal(g.measurements, f.measurements)
    assert list(tmp_path.joinpath("dir with space").iterdir()) == [p]  # no temp files left


def test_missing_states_are_allowed_as_whole_columns():
    f = make_flight()
    st = f.states
    st[["vx", "vy", "vz"]] = np.nan
    g = Flight(f.t, f.inputs, st, None, f.meta.__class__(noise={}))
    assert "vx" not in g.available_states() and "x" in g.available_states()
    st.loc[5, "x"] = np.nan
    with pytest.raises(FlightError, match="'x' is partly NaN"):
        Flight(f.t, f.inputs, st)


@pytest.mark.parametrize("case,match", [
    ("nonmono", "not strictly increasing"),
    ("nonuniform", "not uniform"),
    ("nan_input", "inputs column 'u2' holds NaN"),
    ("nan_time", "NaN"),
    ("missing_col", "missing columns"),
    ("unknown_unit", "unknown unit 'furlongs'"),
    ("short", "at least 2 samples"),
    ("rows", "rows"),
    ("bad_kind", "source_kind"),
    ("unit_missing", "no unit"),
    ("bad_known", "unknown known parameter"),
])
def test_validation_errors(case, match):
    f = make_flight()
    t, U, S, M = f.t.copy(), f.inputs, f.states, f.measurements
    meta = f.meta
    from dataclasses import replace

    if case == "nonmono":
        t[10] = t[8]
    elif case == "nonuniform":
        t[50:] += 0.003
    elif case == "nan_input":
        U.loc[3, "u2"] = np.nan
    elif case == "nan_time":
        t[4] = np.nan
    elif case == "missing_col":
        U = U.drop(columns=["u3"])
    elif case == "unknown_unit":
        meta = replace(meta, units={**meta.units, "battery_voltage": "furlongs"})
    elif case == "short":
        t, U, S, M = t[:1], U.iloc[:1], S.iloc[:1], M.iloc[:1]
    elif case == "rows":
        U = U.iloc[:-1]
    elif case == "bad_kind":
        meta = replace(meta, source_kind="csv")
    elif case == "unit_missing":
        M["mystery"] = 1.0
    elif case == "bad_known":
        meta = replace(meta, known_params={"mass": 1.0})
    with pytest.raises(FlightError, match=match):
        Flight(t, U, S, M, meta)


def test_slice_rebases_time():
    f = make_flight()
    g = f.slice(0.5, 1.0)
    assert g.t[0] == 0.0 and g.n == 51 and g.meta.segment[0] == pytest.approx(10.5)
    np.testing.assert_array_equal(g.S, f.S[50:101])


def test_load_rejects_non_flight_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(FlightError, match="junk.npz"):
        Flight.load(junk)
    with pytest.raises(FlightError, match="no such"):
        Flight.load(tmp_path / "absent.npz")
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(FlightError, match="missing arrays"):
        Flight.load(other)


def test_load_never_unpickles(tmp_path):
    """An npz whose array is a pickled object must be refused, not executed."""
    f = make_flight()
    p = f.save(tmp_path / "a.npz")
    evil = tmp_path / "evil.npz"
    with zipfile.ZipFile(p) as zin, zipfile.ZipFile(evil, "w") as zout:
        for item in zin.namelist():
            if item == "states.npy":
                buf = io.BytesIO()
                np.save(buf, np.array([object()], dtype=object), allow_pickle=True)
                zout.writestr(item, buf.getvalue())
            else:
                zout.writestr(item, zin.read(item))
    with pytest.raises(FlightError, match="evil.npz"):
        Flight.load(evil)


def test_load_rejects_tampered_header(tmp_path):
    f = make_flight()
    p = f.save(tmp_path / "a.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    h = json.loads(bytes(arrays["header"]).decode())
    h["meta"]["colour"] = "red"
    arrays["header"] = np.frombuffer(json.dumps(h).encode(), dtype=np.uint8)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(FlightError, match="colour"):
        Flight.load(bad)


def test_measurement_columns_must_match_time_base():
    f = make_flight()
    with pytest.raises(FlightError, match="'x' has 150 rows"):
        Flight(f.t, f.inputs, f.states, {"x": np.zeros(150)})
    with pytest.raises(FlightError, match="'x' is not numeric"):
        Flight(f.t, f.inputs, f.states, {"x": ["a"] * 200})


def test_save_to_unwritable_place_is_a_clear_error(tmp_path):
    from quadflow.errors import QuadflowError

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(QuadflowError, match="cannot write"):
        make_flight().save(blocker / "sub" / "a.npz")


def test_vehicle_text_names_the_autopilot_and_the_frame_once():
    from quadflow.flight import autopilot_text, frame_text, vehicle_text

    assert autopilot_text("PX4", "PX4 quadflow") == "PX4 quadflow"  # `quadflow info` printed "PX4 PX4 quadflow"
    assert autopilot_text("PX4", "v1.14.0") == "PX4 v1.14.0"
    assert autopilot_text("PX4", "PX4quad") == "PX4 PX4quad"  # only a whole word is the autopilot's name
    assert autopilot_text("ArduPilot", "ArduCopter V3.3") == "ArduPilot ArduCopter V3.3"
    assert autopilot_text("", "") == ""
    assert frame_text("Frame: QUAD/X") == "QUAD/X" and frame_text("QUAD/X") == "QUAD/X"
    assert vehicle_text("ArduPilot", "ArduCopter V3.3", "", "Frame: QUAD, quad X (FRAME=1)") == (
        "ArduPilot ArduCopter V3.3; frame QUAD, quad X (FRAME=1)")
    assert vehicle_text("PX4", "PX4 v1.14", "PX4_FMU_V5", "") == "PX4 v1.14; board PX4_FMU_V5"
