"""quadflow's quadrotor FMU (fmu/) and the fmpy plant wrapper (quadflow.sources.fmu).

Tolerances: FMU vs QuadModel.simulate 1e-9 (same RK4 in the same operation order; observed 0);
analytic checks (motor lag, drag decay) 1e-8, RK4 truncation at h = 2.5 ms being far below that.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from quadflow.errors import ConfigError, FMUError, MappingError
from quadflow.model import STATE_NAMES, QuadModel
from quadflow.params import LAYOUTS, PLUS_PAPER, PX4_QUAD_X, TABLE1, QuadParams, RotorLayout
from quadflow.sources.fmu import (
    FMU_SOURCE_DIR,
    MAPPINGS_DIR,
    MODEL_IDENTIFIER,
    FmuMapping,
    FmuPlant,
    VarMap,
    build_fmu,
)

DT = 0.01
SUB = 4  # substeps per 0.01 s step: step_size 0.0025


@pytest.fixture(scope="session")
def fmu_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_fmu(tmp_path_factory.mktemp("fmu_build"))


@pytest.fixture()
def plant(fmu_path: Path):
    with FmuPlant(fmu_path, start_values={"step_size": DT / SUB}) as p:
        yield p


def _run(plant: FmuPlant, s0, U, dt=DT, params=TABLE1, layout=PLUS_PAPER) -> np.ndarray:
    plant.reset(s0, params, layout)
    return np.array([list(s0)] + [plant.step(u, dt) for u in U])


def _commands(rng: np.random.Generator, n: int, params: QuadParams = TABLE1, spread: float = 0.04) -> np.ndarray:
    hover = math.sqrt(9.81 * params.m / (4 * params.b))
    # a random walk around hover, smooth enough to stay airborne and not flip in 1.5 s
    walk = np.cumsum(rng.normal(0.0, spread / 4, size=(n, 4)), axis=0)
    return hover + np.clip(walk, -spread, spread)


# ====================================================================== build and validation
def test_build_validates_and_holds_sources(fmu_path: Path) -> None:
    import fmpy
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert fmu_path.name == f"{MODEL_IDENTIFIER}.fmu"
    assert validate_fmu(str(fmu_path)) == []
    with zipfile.ZipFile(fmu_path) as zf:
        names = set(zf.namelist())
    assert f"binaries/{fmpy.platform}/{MODEL_IDENTIFIER}.so" in names
    assert {"modelDescription.xml", "sources/quadrotor.c", "sources/fmi2Functions.h", "sources/fmi2FunctionTypes.h",
            "sources/fmi2TypesPlatform.h"} <= names
    md = read_model_description(str(fmu_path))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None and md.modelExchange is None
    assert md.coSimulation.modelIdentifier == MODEL_IDENTIFIER
    assert md.buildConfigurations[0].sourceFileSets[0].sourceFiles == ["quadrotor.c"]


def test_cli_validate(fmu_path: Path) -> None:
    import sys

    res = subprocess.run([sys.executable, "-m", "fmpy", "validate", str(fmu_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "No problems found" in res.stdout


def test_build_is_cached_and_rebuilt_on_force(fmu_path: Path) -> None:
    mtime = fmu_path.stat().st_mtime_ns
    assert build_fmu(fmu_path.parent) == fmu_path
    assert fmu_path.stat().st_mtime_ns == mtime  # not rebuilt: same sources
    out = build_fmu(fmu_path.parent, force=True)
    assert out == fmu_path and fmu_path.stat().st_mtime_ns != mtime


def test_rebuilt_when_sources_change_and_compile_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import quadflow.sources.fmu.build as qfmu

    src = tmp_path / "fmu"
    shutil.copytree(FMU_SOURCE_DIR, src, ignore=shutil.ignore_patterns("build"))
    monkeypatch.setattr(qfmu, "FMU_SOURCE_DIR", src)
    out = tmp_path / "out"
    first = build_fmu(out)
    mtime = first.stat().st_mtime_ns
    c_file = src / "src" / "quadrotor.c"
    c_file.write_text(c_file.read_text() + "\n/* a changed comment */\n")
    assert build_fmu(out).stat().st_mtime_ns != mtime
    c_file.write_text(c_file.read_text() + "\nint broken(void) { return undefined_name; }\n")
    with pytest.raises(FMUError, match=r"(?s)compiling the FMU failed.*undefined_name"):
        build_fmu(out)
    assert first.is_file()  # the last good FMU is left in place, no partial file
    assert [p.name for p in out.iterdir()] == [first.name]
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(FMUError, match="no C compiler found"):
        build_fmu(out, force=True)


def test_sources_in_fmu_rebuild_standalone(fmu_path: Path, tmp_path: Path) -> None:
    """Another tool can rebuild the binary from sources/ alone (the SourceFiles list and the headers)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(tmp_path)
    srcs = tmp_path / "sources"
    res = subprocess.run([cc, "-std=c99", "-Wall", "-Werror", "-O2", "-shared", "-fPIC", "-I", str(srcs),
                          str(srcs / "quadrotor.c"), "-o", str(tmp_path / "x.so"), "-lm"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_every_fmi2_function_is_exported(fmu_path: Path, tmp_path: Path) -> None:
    import ctypes

    import fmpy

    types_h = (FMU_SOURCE_DIR / "include" / "fmi2FunctionTypes.h").read_text()
    names = sorted(set(re.findall(r"\b(fmi2[A-Za-z]+)TYPE\b", types_h)))
    assert len(names) >= 44
    with zipfile.ZipFile(fmu_path) as zf:
        lib = zf.extract(f"binaries/{fmpy.platform}/{MODEL_IDENTIFIER}.so", tmp_path)
    dll = ctypes.CDLL(lib)
    missing = [n for n in names if not hasattr(dll, n)]
    assert missing == []
    dll.fmi2GetVersion.restype = ctypes.c_char_p
    assert dll.fmi2GetVersion() == b"2.0"


def test_value_references_and_guid_agree_between_c_xml_readme() -> None:
    from fmpy import read_model_description

    md = read_model_description(str(FMU_SOURCE_DIR / "modelDescription.xml"))
    c_src = (FMU_SOURCE_DIR / "src" / "quadrotor.c").read_text()
    names = re.search(r"REAL_NAME\[N_REAL\] = \{(.*?)\};", c_src, re.S).group(1)
    c_names = re.findall(r'"([^"]+)"', names)
    reals = sorted((v for v in md.modelVariables if v.type == "Real"), key=lambda v: v.valueReference)
    assert [v.name for v in reals] == c_names
    assert [v.valueReference for v in reals] == list(range(len(c_names)))
    for name, vr in re.findall(r"#define VR_([A-Z0-9_]+) (\d+)", c_src):
        if name in ("SMALL_ANGLE", "GROUND_CONTACT", "ON_GROUND"):
            var = next(v for v in md.modelVariables if v.type == "Boolean" and v.name == name.lower())
            assert var.valueReference == int(vr)
        else:
            assert c_names[int(vr)].lower() == name.lower(), name
    guid = re.search(r'#define MODEL_GUID "([^"]+)"', c_src).group(1)
    assert md.guid == guid
    # the XML start values are the C start values: read them back from a fresh instance
    readme = (Path(__file__).resolve().parents[1] / "fmu" / "README.md").read_text()
    for v in md.modelVariables:
        assert re.search(rf"\|\s*`{re.escape(v.name)}`\s*\|\s*{v.valueReference}\s*\|", readme), v.name


def test_start_values_in_xml_equal_c_defaults(fmu_path: Path) -> None:
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    with FmuPlant(fmu_path) as p:
        for v in md.modelVariables:
            if v.start is not None and v.causality == "parameter":
                want = (v.start == "true") if v.type == "Boolean" else float(v.start)
                assert p.get(v.name) == want, v.name


def test_fmpy_simulate_fmu_runs_it(fmu_path: Path) -> None:
    """A generic master (fmpy.simulate_fmu) can fly it: hover from 5 m stays at 5 m."""
    from fmpy import simulate_fmu

    hover = math.sqrt(9.81 * 0.65 / (4 * 3.5))
    res = simulate_fmu(str(fmu_path), stop_time=1.0, output_interval=0.01,
                       start_values={"z_0": 5.0, "u1": hover, "u2": hover, "u3": hover, "u4": hover})
    assert abs(res["z"][-1] - 5.0) < 1e-9 and res["time"][-1] == pytest.approx(1.0)


# ====================================================================== physics: equal to QuadModel
_ODD = RotorLayout(name="odd", xy=((0.9, -0.4), (-0.7, 0.8), (0.6, 0.5), (-0.8, -0.6)), yaw_sign=(-1, 1, 1, -1))


@pytest.mark.parametrize("layout", [*LAYOUTS.values(), _ODD], ids=lambda lay: lay.name)
def test_trajectory_equals_python_model(fmu_path: Path, layout: RotorLayout) -> None:
    rng = np.random.default_rng(zlib.crc32(layout.name.encode()))
    params = TABLE1.replace(m=0.8, Jz=0.05)
    s0 = np.array([0.3, -0.2, 20.0, 0.5, -0.4, 0.2, 0.05, -0.08, 0.3, 0.2, -0.1, 0.15])
    U = _commands(rng, 150, params)
    for small_angle in (False, True):
        with FmuPlant(fmu_path, start_values={"step_size": DT / SUB, "small_angle": small_angle}) as p:
            S = _run(p, s0, U, params=params, layout=layout)
        ref = QuadModel(layout, small_angle=small_angle).simulate(s0, U, DT, params.groups(), substeps=SUB)
        assert np.all(S[:, 2] > 0)  # airborne throughout
        assert np.max(np.abs(S[:, 6:9])) > 0.1  # the commands did move the attitude
        np.testing.assert_allclose(S, ref, rtol=0, atol=1e-9)


def test_substep_count_is_ceil_of_step_over_step_size(fmu_path: Path) -> None:
    rng = np.random.default_rng(3)
    s0 = np.array([0, 0, 10.0, 0, 0, 0, 0.1, 0.0, 0.0, 0.3, 0.2, 0.1])
    U = _commands(rng, 100)
    # 0.01 / 0.003 -> 4 substeps of 0.0025; 0.01 / 0.02 -> 1 substep of 0.01
    for step_size, n in ((0.003, 4), (0.02, 1), (0.0025, 4), (0.001, 10)):
        with FmuPlant(fmu_path, start_values={"step_size": step_size}) as p:
            S = _run(p, s0, U, layout=PX4_QUAD_X)
        ref = QuadModel(PX4_QUAD_X).simulate(s0, U, DT, TABLE1.groups(), substeps=n)
        np.testing.assert_allclose(S, ref, rtol=0, atol=1e-9)


def test_hover_equilibrium(plant: FmuPlant) -> None:
    u = math.sqrt(9.81 * TABLE1.m / (4 * TABLE1.b))
    s0 = [1.0, 2.0, 3.0, 0, 0, 0, 0, 0, 0.7, 0, 0, 0]
    S = _run(plant, s0, [[u] * 4] * 200, layout=PX4_QUAD_X)
    np.testing.assert_allclose(S, np.tile(s0, (201, 1)), rtol=0, atol=1e-12)


# ====================================================================== ground, lag, drag
def test_ground_contact_zero_thrust_stays_on_ground(plant: FmuPlant) -> None:
    S = _run(plant, [0.0] * 12, [[0.0] * 4] * 100)
    assert np.all(S[:, 2] >= 0.0) and np.all(S == 0.0)
    assert plant.get("on_ground") is True


def test_ground_contact_no_tilting_and_landing(plant: FmuPlant) -> None:
    # a roll torque below lift-off thrust on the ground does not tilt the vehicle through the ground
    S = _run(plant, [0.0] * 12, [[0.2, 0.5, 0.2, 0.0]] * 100)
    assert np.all(S == 0.0)
    # falling from 1 m with the motors off ends resting on the ground
    S = _run(plant, [0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0], [[0.0] * 4] * 100)
    assert np.all(S[:, 2] >= 0.0) and S[-1, 2] == 0.0 and S[-1, 5] == 0.0
    assert np.any(S[:, 5] < -3.0)  # it did fall


def test_take_off_from_ground(plant: FmuPlant) -> None:
    u = 1.1 * math.sqrt(9.81 * TABLE1.m / (4 * TABLE1.b))
    S = _run(plant, [0.0] * 12, [[u] * 4] * 100)
    assert np.all(np.diff(S[:, 2]) > 0) and S[-1, 2] > 0.1
    assert plant.get("on_ground") is False


def test_ground_contact_off_falls_through(fmu_path: Path) -> None:
    with FmuPlant(fmu_path, start_values={"ground_contact": False, "step_size": 0.0025}) as p:
        S = _run(p, [0.0] * 12, [[0.0] * 4] * 50)
    np.testing.assert_allclose(S[-1, 2], -0.5 * 9.81 * 0.5**2, rtol=1e-12)


def test_motor_lag_first_order_and_off_by_default(fmu_path: Path) -> None:
    rng = np.random.default_rng(5)
    s0 = [0, 0, 10.0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    U = _commands(rng, 100)
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025}) as p:
        off = _run(p, s0, U)
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025, "tau_motor": 0.0}) as p:
        zero = _run(p, s0, U)
    tau = 0.05
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025, "tau_motor": tau}) as p:
        on = _run(p, s0, U)
        # step response of the lag: um starts at the inputs' value at initialisation (0), then follows u
        p.reset(s0, TABLE1, PLUS_PAPER)
        for _ in range(10):
            p.step([0.6] * 4, DT)
        assert p.get("um1") == pytest.approx(0.6 * (1 - math.exp(-0.1 / tau)), abs=1e-8)
    np.testing.assert_array_equal(off, zero)
    assert np.max(np.abs(on - off)) > 1e-3


def test_linear_drag_decays_velocity_and_off_by_default(fmu_path: Path) -> None:
    u = math.sqrt(9.81 * TABLE1.m / (4 * TABLE1.b))
    s0 = [0, 0, 10.0, 2.0, -1.0, 0, 0, 0, 0, 0, 0, 0]
    c = 0.4
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025, "drag_x": c, "drag_y": 2 * c}) as p:
        S = _run(p, s0, [[u] * 4] * 100)
    t = 1.0
    assert S[-1, 3] == pytest.approx(2.0 * math.exp(-c * t), abs=1e-8)
    assert S[-1, 4] == pytest.approx(-1.0 * math.exp(-2 * c * t), abs=1e-8)
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025}) as p:
        S0 = _run(p, s0, [[u] * 4] * 100)
    assert S0[-1, 3] == 2.0 and S0[-1, 4] == -1.0


# ====================================================================== reset, state, protocol
def test_reset_and_rerun_identical(plant: FmuPlant) -> None:
    rng = np.random.default_rng(11)
    s0 = [0, 0, 10.0, 0.1, 0, 0, 0.02, 0, 0, 0, 0, 0]
    U = _commands(rng, 120)
    a = _run(plant, s0, U)
    b = _run(plant, s0, U)
    np.testing.assert_array_equal(a, b)
    c = _run(plant, s0, U, params=TABLE1.replace(b=3.6))
    assert np.max(np.abs(c - a)) > 1e-3
    np.testing.assert_array_equal(_run(plant, s0, U), a)  # parameters from the previous reset do not leak
    assert plant.time == pytest.approx(1.2)


def test_fmu_state_get_set(plant: FmuPlant) -> None:
    plant.reset([0, 0, 5.0] + [0.0] * 9, TABLE1, PLUS_PAPER)
    sl = plant._slave
    plant.step([0.7, 0.68, 0.66, 0.68], DT)
    st = sl.getFMUstate()
    a = [plant.step([0.7, 0.6, 0.7, 0.6], DT) for _ in range(5)]
    sl.setFMUstate(st)
    b = [plant.step([0.7, 0.6, 0.7, 0.6], DT) for _ in range(5)]
    sl.freeFMUstate(st)
    assert a == b


def test_ned_mapping_converts(fmu_path: Path, tmp_path: Path) -> None:
    """Our FMU read through a NED mapping: states come back sign-flipped, s0 is set through the inverse."""
    rng = np.random.default_rng(2)
    s0 = [0.3, -0.2, 20.0, 0.5, -0.4, 0.2, 0.05, -0.08, 0.3, 0.2, -0.1, 0.15]
    U = _commands(rng, 50)
    d = FmuMapping.default().to_dict() | {"frame": "ned"}
    path = FmuMapping.from_dict(d, "x").save(tmp_path / "ned.json")
    m = FmuMapping.load(path)
    assert m.frame == "ned" and m.source == str(path)
    sign = np.array([1, -1, -1, 1, -1, -1, 1, -1, -1, 1, -1, -1.0])
    sv = {"step_size": 0.0025, "ground_contact": False}  # NED z of a vehicle 20 m up is -20
    with FmuPlant(fmu_path, m, start_values=sv) as p:
        S = _run(p, s0, U)
        assert p.get("z") == pytest.approx(-S[-1, 2])  # the FMU itself holds the flipped values
    with FmuPlant(fmu_path, start_values=sv) as p:
        ref = _run(p, list(np.array(s0) * sign), U)
    np.testing.assert_allclose(S, ref * sign, rtol=0, atol=0)


def test_shipped_mapping_files_load() -> None:
    assert FmuMapping.load(MAPPINGS_DIR / "quadflow_quadrotor.json") == FmuMapping.default()
    ex = FmuMapping.load(MAPPINGS_DIR / "example_ned_deg.json")
    assert ex.frame == "ned" and ex.states[6] == VarMap("euler_deg[1]", unit="deg") and set(ex.parameters) == {"m", "b"}


def test_scaled_mapping_with_units(fmu_path: Path, tmp_path: Path) -> None:
    """scale/offset conversions round-trip (pretend the FMU's x is in cm and u1 has an offset)."""
    d = FmuMapping.default().to_dict()
    d["states"]["x"] = {"name": "x", "scale": 1.0}  # FMU declares m: scale 1 is consistent
    d["inputs"]["u1"] = {"name": "u1", "scale": 2.0, "offset": 0.1}  # model u = 2 fmu + 0.1
    p_ = tmp_path / "m.json"
    p_.write_text(json.dumps(d))
    hover = math.sqrt(9.81 * TABLE1.m / (4 * TABLE1.b))
    with FmuPlant(fmu_path, p_) as p:
        p.reset([0, 0, 5.0] + [0.0] * 9, TABLE1, PLUS_PAPER)
        p.step([hover] * 4, DT)
        assert p.get("u1") == pytest.approx((hover - 0.1) / 2.0, abs=1e-15)


def test_foreign_names_and_declared_units(fmu_path: Path, tmp_path: Path) -> None:
    """An FMU with other variable names and declared units (x in mm, psi in deg): the mapping derives the scales
    from the declared units, both ways (states out, initial state in). Built from ours by rewriting its XML, so
    the binary still computes in m/rad: the plant must return x * 1e-3 and psi * pi/180 of the reference."""
    rename = {n: f"body.{n}" for n in STATE_NAMES} | {f"{n}_0": f"start.{n}" for n in STATE_NAMES}
    rename |= {f"u{i}": f"cmd[{i}]" for i in range(1, 5)}

    def edit(xml: str) -> str:
        for old, new in rename.items():
            xml = xml.replace(f'name="{old}"', f'name="{new}"')
        for var in ("body.x", "start.x"):
            xml = re.sub(rf'(name="{re.escape(var)}".*?)unit="m"', r'\1unit="mm"', xml)
        for var in ("body.psi", "start.psi"):
            xml = re.sub(rf'(name="{re.escape(var)}".*?)unit="rad"', r'\1unit="deg"', xml)
        return xml.replace("<UnitDefinitions>", '<UnitDefinitions><Unit name="mm"><BaseUnit m="1" factor="0.001"/>'
                           '</Unit><Unit name="deg"><BaseUnit rad="1" factor="0.017453292519943295"/></Unit>')

    foreign = _rewrite_md(fmu_path, tmp_path / "foreign.fmu", edit)
    mapping = {"frame": "flu", "inputs": {f"u{i}": f"cmd[{i}]" for i in range(1, 5)},
               "states": {n: f"body.{n}" for n in STATE_NAMES},
               "initial_state": {n: f"start.{n}" for n in STATE_NAMES}}
    (tmp_path / "foreign.json").write_text(json.dumps(mapping))
    rng = np.random.default_rng(8)
    s0 = [0.3, -0.2, 20.0, 0.5, -0.4, 0.2, 0.05, -0.08, 0.3, 0.2, -0.1, 0.15]
    U = _commands(rng, 50)
    with FmuPlant(foreign, tmp_path / "foreign.json", start_values={"step_size": 0.0025}) as p:
        S = _run(p, s0, U, params=None, layout=None)
    fs = np.ones(12)
    fs[0], fs[8] = 1e-3, math.pi / 180
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025}) as p:
        ref = _run(p, list(np.array(s0) / fs), U)  # what the binary computes from the raw FMU values
    np.testing.assert_allclose(S, ref * fs, rtol=1e-15, atol=1e-15)


# ====================================================================== errors
def test_missing_not_zip_not_fmu(tmp_path: Path) -> None:
    with pytest.raises(FMUError, match="no such FMU file"):
        FmuPlant(tmp_path / "nope.fmu")
    bad = tmp_path / "text.fmu"
    bad.write_text("hello")
    with pytest.raises(FMUError, match=r"text\.fmu.*not a zip"):
        FmuPlant(bad)
    z = tmp_path / "empty.fmu"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("readme.txt", "x")
    with pytest.raises(FMUError, match=r"empty\.fmu.*no modelDescription\.xml.*readme\.txt"):
        FmuPlant(z)


def _rewrite_md(fmu_path: Path, out: Path, edit) -> Path:
    with zipfile.ZipFile(fmu_path) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return out


def test_model_exchange_only_and_fmi3(fmu_path: Path, tmp_path: Path) -> None:
    def to_me(xml: str) -> str:
        xml = re.sub(r"<CoSimulation .*?</CoSimulation>", '<ModelExchange modelIdentifier="quadflow_quadrotor"/>',
                     xml, flags=re.S)
        return xml

    me = _rewrite_md(fmu_path, tmp_path / "me.fmu", to_me)
    with pytest.raises(FMUError, match=r"me\.fmu.*no CoSimulation element"):
        FmuPlant(me)
    fmi3 = tmp_path / "fmi3.fmu"
    with zipfile.ZipFile(fmi3, "w") as zf:
        zf.writestr("modelDescription.xml", '<?xml version="1.0" encoding="UTF-8"?>\n<fmiModelDescription '
                    'fmiVersion="3.0" modelName="q" instantiationToken="{x}"><CoSimulation modelIdentifier="q"/>'
                    '<ModelVariables><Float64 name="time" valueReference="0" causality="independent" '
                    'variability="continuous"/></ModelVariables><ModelStructure/></fmiModelDescription>')
    with pytest.raises(FMUError, match="FMI 3.0 .*not supported yet"):
        FmuPlant(fmi3)


def test_mapping_errors(fmu_path: Path, tmp_path: Path) -> None:
    base = FmuMapping.default().to_dict()

    def write(d: dict, name: str) -> Path:
        p = tmp_path / name
        p.write_text(json.dumps(d))
        return p

    d = json.loads(json.dumps(base))
    d["states"]["x"] = "pos_north"
    with pytest.raises(MappingError, match=r"absent\.json.*'x'.*'pos_north'.*output/local variables are: .*phi"):
        FmuPlant(fmu_path, write(d, "absent.json"))
    d = json.loads(json.dumps(base))
    d["inputs"]["u1"] = "um1"
    with pytest.raises(MappingError, match=r"causal\.json.*input 'u1'.*'um1'.*causality 'output'"):
        FmuPlant(fmu_path, write(d, "causal.json"))
    d = json.loads(json.dumps(base))
    d["states"]["phi"] = {"name": "phi", "unit": "deg"}
    with pytest.raises(MappingError, match=r"unit\.json.*unit mismatch.*'phi'.*'rad'.*'deg'"):
        FmuPlant(fmu_path, write(d, "unit.json"))
    d = json.loads(json.dumps(base))
    d["states"]["phi"] = {"name": "phi", "scale": 0.017453292519943295}
    with pytest.raises(MappingError, match=r"unit mismatch.*needs scale 1 .*0\.01745"):
        FmuPlant(fmu_path, write(d, "scale.json"))
    d = json.loads(json.dumps(base))
    d["states"]["z"] = "u3"
    d["inputs"]["u3"] = "z"
    with pytest.raises(MappingError, match="causality"):
        FmuPlant(fmu_path, write(d, "swap.json"))
    d = json.loads(json.dumps(base))
    d["statez"] = {}
    with pytest.raises(MappingError, match=r"typo\.json.*unknown key.*statez"):
        FmuMapping.load(write(d, "typo.json"))
    d = json.loads(json.dumps(base))
    del d["states"]["w3"]
    with pytest.raises(MappingError, match=r"short\.json.*missing \['w3'\]"):
        FmuMapping.load(write(d, "short.json"))
    with pytest.raises(MappingError, match="no such mapping file"):
        FmuMapping.load(tmp_path / "none.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(MappingError, match=r"broken\.json.*not a readable JSON"):
        FmuMapping.load(tmp_path / "broken.json")
    with pytest.raises(MappingError, match="more than once"):
        FmuMapping(inputs=tuple(VarMap("u1") for _ in range(4)), states=tuple(VarMap(n) for n in STATE_NAMES))


def test_unmapped_parameters_and_initial_state(fmu_path: Path, tmp_path: Path) -> None:
    d = FmuMapping.default().to_dict()
    del d["parameters"], d["initial_state"]
    m = FmuMapping.from_dict(d, "bare")
    with FmuPlant(fmu_path, m) as p:
        with pytest.raises(MappingError, match=r"bare.*no FMU parameter for \['m'.*parameters are: .*Jx"):
            p.reset([0.0] * 12, TABLE1, None)
        assert p.reset([0.0] * 12) == [0.0] * 12  # the FMU's own parameters and initial state (all 0)
        assert p.true_params is None and p.layout is None and p.param_values == {}
        # without initial_state the FMU starts where it is; reset says where (fly() then offsets the mission)
        assert p.reset([0, 0, 5.0] + [0.0] * 9)[2] == 0.0


def test_own_values_kept_unless_asked(fmu_path: Path) -> None:
    """params None: the FMU's own start values are the truth (read after initialisation); a mapping of some
    parameters sets only those; a QuadParams sets all seven."""
    from quadflow.sources.cosim import fly

    with FmuPlant(fmu_path, start_values={"m": 0.8, "tau_motor": 0.0}) as p:
        assert p.declared_params["m"] == 0.65 and p.declared_params["yaw_sign2"] == -1.0  # model description
        f = fly("hover_steps", plant=p, duration=1.0)
        assert f.meta.true_params == TABLE1.replace(m=0.8) and p.get("m") == 0.8 and f.meta.layout == PLUS_PAPER
        assert any("FMU's own parameter values" in n for n in f.meta.notes)
        f = fly("hover_steps", plant=p, duration=1.0, params={"b": 4.0})
        assert f.meta.true_params == TABLE1.replace(m=0.8, b=4.0) and p.get("b") == 4.0
        f = fly("hover_steps", plant=p, duration=1.0, params=TABLE1, layout=PX4_QUAD_X)
        assert f.meta.true_params == TABLE1 and f.meta.layout == PX4_QUAD_X and p.get("xhat1") == pytest.approx(
            2 ** -0.5)
        with pytest.raises(ConfigError, match="unknown parameter"):
            p.reset([0.0] * 12, {"mass": 1.0})


def test_start_state_offsets_the_mission_or_is_refused(fmu_path: Path) -> None:
    from quadflow.sources.cosim import fly

    d = FmuMapping.default().to_dict()
    del d["initial_state"]
    m = FmuMapping.from_dict(d, "no_init")
    with FmuPlant(fmu_path, m, start_values={"x_0": 3.0, "z_0": 2.0, "psi_0": 0.5}) as p:
        f = fly("hover_steps", plant=p, duration=4.0, noise={})
        assert f.meta.extra["mission_offset"] == pytest.approx({"x": 3.0, "z": 1.0, "psi": 0.5})
        assert f.S[0, :3] == pytest.approx([3.0, 0.0, 2.0])
        assert abs(f.S[-1, 0] - 3.5) < 0.05 and abs(f.S[-1, 2] - 2.0) < 0.05  # x step of 0.5 m from the offset start
    with FmuPlant(fmu_path, m, start_values={"phi_0": 0.3, "vx_0": 1.0}) as p:
        with pytest.raises(ConfigError, match=r"quadflow_quadrotor\.fmu starts in a state the mission cannot be "
                                              r"moved to: vx = 1 m/s \(mission start 0\), phi = 0\.3 rad"):
            fly("hover_steps", plant=p, duration=1.0)


def test_adapter_mappings_round_trip_and_are_checked(tmp_path: Path) -> None:
    d = {"frame": "enu", "euler_order": "XYZ", "layout": "px4_quad_x",
         "inputs": {"kind": "rotor_speed", "omega_max": {"value": 9000, "unit": "rpm"},
                    **{f"u{i}": {"name": f"w{i}", "unit": "rpm", "min": 0.0} for i in range(1, 5)}},
         "states": {**{n: n for n in ("x", "y", "z", "vx", "vy", "vz")}, "phi": "a", "theta": "b", "psi": "c",
                    "dphi": "da", "dtheta": "db", "dpsi": "dc"},
         "parameters": {"m": "mass", "b": 6.0, "d": {"value": 210, "unit": "mm"}}}
    m = FmuMapping.from_dict(d, "x")
    assert m.input_kind == "rotor_speed" and m.input_options["omega_max"].value == pytest.approx(9000 * math.pi / 30)
    assert m.parameters["d"].value == pytest.approx(0.21) and m.state_keys[-1] == "dpsi" and m.attitude == "euler"
    assert FmuMapping.from_dict(m.to_dict(), "y") == m
    bad = [({"inputs": {"kind": "rotor_speed", **d["inputs"]} | {"omega_max": None}}, "omega_max"),
           ({"inputs": {k: v for k, v in d["inputs"].items() if k != "omega_max"}}, "need \"omega_max\""),
           ({"inputs": {"kind": "warp", "u1": "a"}}, "kind 'warp' is not one of"),
           ({"inputs": {"kind": "thrust_torque", "thrust": "T", "tau_x": "a", "tau_y": "b", "tau_z": "c"}},
            "need the virtual rotor's \\['k'\\]"),
           ({"inputs": {"kind": "thrust_attitude", "thrust": "T", "phi": "a", "theta": "b", "psi": "c",
                        "yaw_rate": "r"}}, "inputs mixes"),
           ({"states": {**d["states"], "qw": "q"}}, "states mixes"),
           ({"euler_order": "ZXZ"}, "euler_order 'ZXZ'"),
           ({"layout": "hexa"}, "layout 'hexa' is not a preset"),
           ({"parameters": {"d": {"value": 2, "unit": "kg"}}}, "'kg' cannot be converted to 'm'"),
           ({"initial_state": {n: f"{n}0" for n in STATE_NAMES}}, "initial_state is supported for ZYX")]
    for change, msg in bad:
        with pytest.raises(MappingError, match=msg):
            FmuMapping.from_dict(d | change, "bad")


def test_source_fmu_compiled_with_fmpy_build(fmu_path: Path, tmp_path: Path) -> None:
    """An FMU without a binary for this platform is compiled from its sources/ with fmpy.build.build_platform_binary
    (quadflow's own FMU, binary removed: same trajectory); without sources it is a clear error."""
    if shutil.which("cmake") is None:
        pytest.skip("fmpy.build.build_platform_binary needs CMake")

    def strip(out: Path, keep_sources: bool) -> Path:
        with zipfile.ZipFile(fmu_path) as zin, zipfile.ZipFile(out, "w") as zout:
            for item in zin.namelist():
                if not item.startswith("binaries/") and (keep_sources or not item.startswith("sources/")):
                    zout.writestr(item, zin.read(item))
        return out

    rng = np.random.default_rng(5)
    U = _commands(rng, 30)
    s0 = [0, 0, 5.0] + [0.0] * 9
    with FmuPlant(strip(tmp_path / "src.fmu", True), start_values={"step_size": 0.0025}) as p:
        assert p.compiled_from_sources and "compiled here" in p.description
        a = _run(p, s0, U)
    with FmuPlant(fmu_path, start_values={"step_size": 0.0025}) as p:
        b = _run(p, s0, U)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    with pytest.raises(FMUError, match=r"nobin\.fmu: no binary for this platform.*no C sources.*binaries inside: "
                                       r"none"):
        FmuPlant(strip(tmp_path / "nobin.fmu", False))


def test_step_and_reset_input_errors(plant: FmuPlant, fmu_path: Path) -> None:
    with pytest.raises(FMUError, match="reset"):
        plant.step([0.5] * 4, DT)
    plant.reset([0, 0, 5.0] + [0.0] * 9, TABLE1, PLUS_PAPER)
    with pytest.raises(ConfigError, match="finite"):
        plant.step([0.5, float("nan"), 0.5, 0.5], DT)
    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(ConfigError, match="dt must be finite and > 0"):
            plant.step([0.5] * 4, dt)
    with pytest.raises(ConfigError, match="4 commands"):
        plant.step([0.5] * 3, DT)
    with pytest.raises(ConfigError, match="4 numbers"):
        plant.step(["a", 0.5, 0.5, 0.5], DT)
    # numpy commands of any float type are fine
    s0 = [0, 0, 5.0] + [0.0] * 9
    plant.reset(s0, TABLE1, PLUS_PAPER)
    a = plant.step(np.full(4, 0.5, dtype=np.float32), DT)
    plant.reset(s0, TABLE1, PLUS_PAPER)
    assert plant.step([0.5] * 4, DT) == a and isinstance(a, list) and len(a) == 12
    with pytest.raises(ConfigError, match="12 finite"):
        plant.reset([0.0] * 11, TABLE1, PLUS_PAPER)
    with pytest.raises(ConfigError, match="start_values names 'stepsize'.*step_size"):
        FmuPlant(fmu_path, start_values={"stepsize": 0.001})
    with pytest.raises(ConfigError, match=r"start_values\['small_angle'\].*Boolean, got 1"):
        FmuPlant(fmu_path, start_values={"small_angle": 1})
    with pytest.raises(ConfigError, match=r"start_values\['x'\].*causality 'output'"):
        FmuPlant(fmu_path, start_values={"x": 1.0})
    with pytest.raises(ConfigError, match=r"start_values\['step_size'\].*Real, got nan"):
        FmuPlant(fmu_path, start_values={"step_size": float("nan")})
    # a bad parameter is rejected by the FMU, with its message
    with pytest.raises(FMUError, match="parameter tau_motor must be finite and >= 0"):
        with FmuPlant(fmu_path, start_values={"tau_motor": -1.0}) as p:
            p.reset([0.0] * 12, TABLE1, PLUS_PAPER)
    with pytest.raises(FMUError, match="z_0 = -1 is below the ground"):
        plant.reset([0, 0, -1.0] + [0.0] * 9, TABLE1, PLUS_PAPER)
    plant.reset([0, 0, 5.0] + [0.0] * 9, TABLE1, PLUS_PAPER)  # usable again after a failed reset
    assert plant.step([0.0] * 4, DT)[2] < 5.0
    unzipped = plant._unzip  # extracted once, in __init__, and removed by close()
    assert unzipped.is_dir() and plant.source_kind == "fmu" and "quadflow_quadrotor" in plant.description
    plant.close()
    assert not unzipped.exists()
    with pytest.raises(FMUError, match="closed"):
        plant.step([0.5] * 4, DT)
    plant.close()  # idempotent


def test_diverging_state_is_an_fmu_error(fmu_path: Path) -> None:
    with FmuPlant(fmu_path, start_values={"ground_contact": False}) as p:
        p.reset([0.0] * 12, TABLE1, PLUS_PAPER)
        with pytest.raises(FMUError, match="non-finite"):
            for _ in range(100):
                p.step([1e200, 0, 0, 0], 1.0)
        with pytest.raises(FMUError, match="reset"):
            p.step([0.5] * 4, DT)
        p.reset([0.0] * 12, TABLE1, PLUS_PAPER)  # and it recovers
        assert p.step([0.0] * 4, DT) is not None


def test_mapping_units_are_checked_against_the_fmus_declared_units(fmu_path: Path, tmp_path: Path) -> None:
    """A mapping's unit is compared with the unit the FMU declares by meaning, not spelling: another spelling of
    the same unit is accepted, another unit of the same dimension (a scale conflict) is refused naming both."""
    base = FmuMapping.default().to_dict()

    def plant_with(key: str, spec: dict, name: str) -> FmuPlant:
        d = json.loads(json.dumps(base))
        d["states"][key] = spec
        p = tmp_path / name
        p.write_text(json.dumps(d))
        return FmuPlant(fmu_path, p)

    with plant_with("w1", {"name": "w1", "unit": "rad.s-1"}, "spelling.json") as plant:  # FMU declares rad/s
        plant.reset(np.zeros(12), TABLE1, PLUS_PAPER)
        assert plant.step([0.5] * 4, DT)[9] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(MappingError, match=r"conflict\.json.*unit mismatch.*'w1'.*'rad/s'.*'deg/s'"):
        plant_with("w1", {"name": "w1", "unit": "deg/s"}, "conflict.json")
