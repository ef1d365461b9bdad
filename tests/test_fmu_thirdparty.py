"""FMUs quadflow did not build, flown through mapping files (issue 14).

- ``../shared/fmus/UAV.fmu`` (20-sim; throttle + attitude set-points + yaw-rate; drag; battery; places itself at
  (5, 5, 0.5)) through ``quadflow/sources/fmu/mappings/uav_20sim_setpoints.json``: the paper mission and the hover
  steps in closed loop within 0.5 m of the (offset) reference, and a report that says what set-point data can and
  cannot determine.
- ``fmu/thirdparty/quadrotor_ned.py`` exported by pythonfmu (NED/FRD, quaternion, rotor speeds in rpm, body rates in
  deg/s; PX4 quad-X) through ``quadflow/sources/fmu/mappings/thirdparty_quadrotor_ned.json``: it flies, and least
  squares recovers its rotor-level groups within 1 % of its own parameter values; its other input modes and outputs
  check the input adapters (rotor thrusts, thrust + torques) and output adapters (ZYX in degrees, XYZ, Euler-angle
  rates).
- A source-only FMU is compiled with fmpy.build.build_platform_binary; bad mappings fail naming the FMU's variables;
  a flight that fails mid-way is reported once.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from quadflow.control import get_mission
from quadflow.errors import FMUError, MappingError
from quadflow.params import GROUP_NAMES, PX4_QUAD_X
from quadflow.sources.cosim import fly, fly_fmu
from quadflow.sources.fmu import MAPPINGS_DIR, FmuMapping, FmuPlant

UAV = Path(__file__).resolve().parents[2] / "shared" / "fmus" / "UAV.fmu"
UAV_MAP = MAPPINGS_DIR / "uav_20sim_setpoints.json"
TP_MODEL = Path(__file__).resolve().parents[1] / "fmu" / "thirdparty" / "quadrotor_ned.py"
TP_MAP = MAPPINGS_DIR / "thirdparty_quadrotor_ned.json"

needs_uav = pytest.mark.skipif(not UAV.is_file(), reason=f"{UAV} not present")


@pytest.fixture(scope="module")
def tp_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """QuadrotorNED.fmu built by pythonfmu from the model file in the repository."""
    pytest.importorskip("pythonfmu", reason="pythonfmu (test extra) exports the third-party FMU")
    out = tmp_path_factory.mktemp("pythonfmu")
    res = subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(TP_MODEL), "-d", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    return out / "QuadrotorNED.fmu"


def _offset_ref(flight, mission: str) -> np.ndarray:
    ref = get_mission(mission).reference(len(flight.t), 1.0 / flight.meta.sample_rate)
    off = flight.meta.extra.get("mission_offset", {})
    return ref.pos + np.array([off.get("x", 0.0), off.get("y", 0.0), off.get("z", 0.0)])


# ====================================================================== third-party rotor-level FMU (pythonfmu)
def test_pythonfmu_export_is_a_valid_fmu_fmpy_simulates(tp_fmu: Path) -> None:
    import fmpy
    from fmpy import read_model_description

    md = read_model_description(str(tp_fmu), validate=True)
    assert md.fmiVersion == "2.0" and md.coSimulation is not None and "pythonfmu" in (md.generationTool or "").lower()
    hover = 60 / (2 * math.pi) * math.sqrt(0.9 * 9.81 / (4 * 6.1e-6))  # rpm that balances the weight
    res = fmpy.simulate_fmu(str(tp_fmu), stop_time=0.5, output_interval=0.1, output=["pos_d", "q0"],
                            start_values={f"rpm{i}": hover for i in range(1, 5)})
    assert res["pos_d"][-1] == pytest.approx(-3.0, abs=1e-9) and res["q0"][-1] == pytest.approx(1.0)


def test_thirdparty_fmu_flies_and_lsq_recovers_its_groups(tp_fmu: Path) -> None:
    from quadflow.identify import fit

    f = fly_fmu("paper", fmu=tp_fmu, mapping=TP_MAP, seed=0)
    truth = f.meta.true_params  # the FMU's own values: b = kF omega_max^2, k = kM omega_max^2
    w = 9500 * 2 * math.pi / 60
    assert truth is not None and truth.m == 0.9 and truth.Jz == 0.0139
    assert truth.b == pytest.approx(6.1e-6 * w * w, rel=1e-12) and truth.k == pytest.approx(1.05e-7 * w * w)
    assert f.meta.layout == PX4_QUAD_X and f.meta.input_kind == "normalized"
    # it places itself 1 m north, 2 m east, 3 m up: NED (1, 2, -3) is z-up (1, -2, 3), and the mission follows
    assert f.meta.extra["mission_offset"] == pytest.approx({"x": 1.0, "y": -2.0, "z": 3.0})
    err = np.linalg.norm(f.S[:, :3] - _offset_ref(f, "paper"), axis=1)
    assert err.max() < 0.1
    r = fit(f, "lsq")
    tg = truth.groups()
    rel = {g: (r.groups[g].value - tg[i]) / tg[i] for i, g in enumerate(GROUP_NAMES)}
    print("LSQ relative errors on the pythonfmu FMU:", {g: f"{v:+.3%}" for g, v in rel.items()})
    for g in ("b_over_m", "db_over_Jx", "db_over_Jy", "k_over_Jz"):
        assert abs(rel[g]) < 0.01, (g, rel[g])


def _variant(mapping: dict, **changes) -> dict:
    d = json.loads(json.dumps(mapping))
    for k, v in changes.items():
        d[k] = v
    return d


def test_input_and_output_adapters_agree(tp_fmu: Path, tmp_path: Path) -> None:
    """The same normalised commands through the rpm, per-rotor thrust and thrust+torque adapters, read back as a
    quaternion, ZYX Euler angles in degrees with body rates, and XYZ Euler angles with Euler-angle rates: one
    trajectory (to rounding)."""
    base = json.loads(TP_MAP.read_text())
    w2 = (9500 * 2 * math.pi / 60) ** 2
    rotor = {**base["parameters"], "b": 6.1e-6 * w2, "k": 1.05e-7 * w2}  # the virtual rotor: numbers in the mapping
    rotor_thrust = _variant(base, inputs={"kind": "rotor_thrust", **{f"u{i}": f"thrust{i}" for i in range(1, 5)}},
                            parameters=rotor)
    thrust_torque = _variant(base, inputs={"kind": "thrust_torque", "thrust": "thrust_total", "tau_x": "torque_x",
                                           "tau_y": "torque_y", "tau_z": "torque_z"}, parameters=rotor)
    pos = {k: base["states"][k] for k in ("x", "y", "z", "vx", "vy", "vz")}
    zyx_deg = _variant(base, states={**pos, "phi": {"name": "roll_deg", "unit": "deg"},
                                     "theta": {"name": "pitch_deg", "unit": "deg"},
                                     "psi": {"name": "yaw_deg", "unit": "deg"},
                                     **{k: base["states"][k] for k in ("w1", "w2", "w3")}})
    xyz_rates = _variant(base, euler_order="XYZ", states={**pos, "phi": "ax_xyz", "theta": "ay_xyz", "psi": "az_xyz",
                                                          "w1": base["states"]["w1"], "w2": base["states"]["w2"],
                                                          "w3": base["states"]["w3"]})
    zyx_rates = _variant(base, states={**pos, "phi": {"name": "roll_deg", "unit": "deg"},
                                       "theta": {"name": "pitch_deg", "unit": "deg"},
                                       "psi": {"name": "yaw_deg", "unit": "deg"},
                                       "dphi": "roll_rate", "dtheta": "pitch_rate", "dpsi": "yaw_rate"})
    rng = np.random.default_rng(3)
    U = 0.605 + np.clip(np.cumsum(rng.normal(0, 0.01, (80, 4)), axis=0), -0.05, 0.05)

    def run(d: dict, mode: int) -> np.ndarray:
        p = tmp_path / f"m{len(list(tmp_path.iterdir()))}.json"
        p.write_text(json.dumps(d))
        with FmuPlant(tp_fmu, p, start_values={"input_mode": mode}) as pl:
            S = [pl.reset([0.0] * 12)]
            S += [pl.step(u, 0.01) for u in U]
            assert pl.true_params is not None and pl.layout == PX4_QUAD_X
        return np.array(S)

    ref = run(base, 0)
    assert ref[0, :3] == pytest.approx([1.0, -2.0, 3.0]) and np.abs(ref[-1, 6:9]).max() > 0.01  # it moved
    for d, mode, tol in ((rotor_thrust, 1, 1e-9), (thrust_torque, 2, 1e-9), (base, 0, 0.0), (zyx_deg, 0, 1e-9),
                         (xyz_rates, 0, 1e-9), (zyx_rates, 0, 1e-9)):
        np.testing.assert_allclose(run(d, mode), ref, rtol=0, atol=tol)


def test_cli_identify_and_demo_take_fmu_and_mapping(tp_fmu: Path, tmp_path: Path, capsys) -> None:
    from quadflow.cli import main

    rc = main(["identify", "--mission", "hover_steps", "--fmu", str(tp_fmu), "--mapping", str(TP_MAP),
               "--methods", "lsq", "--no-figures", "-o", str(tmp_path / "rep")])
    out = capsys.readouterr().out
    assert rc == 0 and "truth" in out, out
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["meta"]["source_file"].endswith("QuadrotorNED.fmu")


# ====================================================================== the 20-sim set-point FMU
@needs_uav
@pytest.mark.parametrize("mission", ["paper", "hover_steps"])
def test_uav_fmu_flies_missions_within_half_a_metre(mission: str) -> None:
    f = fly_fmu(mission, fmu=UAV, mapping=UAV_MAP, seed=0)
    assert f.meta.input_kind == "setpoint" and f.meta.true_params is None
    assert f.meta.units["u2"] == "rad" and f.meta.units["u4"] == "rad/s"
    off = f.meta.extra["mission_offset"]  # it places itself at (5, 5, 0.5) in fmi2SetupExperiment
    assert off["x"] == 5.0 and off["y"] == 5.0 and f.S[0, :3] == pytest.approx([5.0, 5.0, 0.5])
    e = f.S[:, :3] - _offset_ref(f, mission)
    if mission == "paper":
        print(f"UAV.fmu paper mission: max tracking error {np.linalg.norm(e, axis=1).max():.3f} m")
        assert np.linalg.norm(e, axis=1).max() < 0.5
    else:  # steps of 0.5 m: never further off than a step, settled 2 s after each
        print(f"UAV.fmu hover steps: max per-axis error {np.abs(e).max(0).round(3)} m")
        assert np.abs(e).max() <= 0.5 + 1e-9
        for ts in (2.0, 4.0, 6.0, 8.0, 10.0):
            assert np.abs(e[int(ts * 100) + 199]).max() < 0.05
    assert 0.0 <= f.U[:, 0].min() and f.U[:, 0].max() <= 1.0 and np.abs(f.U[:, 3]).max() <= 0.32 + 1e-12


@needs_uav
def test_uav_report_says_what_setpoint_data_determine() -> None:
    from quadflow.pipeline import identify_flight, mission_text

    f = fly_fmu("hover_steps", fmu=UAV, mapping=UAV_MAP, seed=0, duration=8.0)
    resp = f.meta.extra["setpoint_response"]
    for ch in ("phi", "theta"):  # its attitude response: (sp - angle) * 8 /s, a time constant of 0.125 s
        assert resp[ch]["tau_s"] == pytest.approx(0.125, rel=0.1)
    assert resp["hover_thrust"]["value"] == pytest.approx(9.81 / (4 * 4.25 * 1.45982142857143), rel=0.02)
    rep = identify_flight(f, methods=["lsq"], holdout=0.0)
    msg = rep.failures["lsq"]
    assert "cannot be determined" in msg and "b/m" in msg and "hover thrust" in msg and "time constants" in msg
    text = mission_text(rep)
    assert text.count("FAILED") == 1 and "true parameters of UAV.fmu are unknown" in text


@needs_uav
def test_source_only_fmu_is_compiled_with_fmpy(tmp_path: Path) -> None:
    if shutil.which("cmake") is None:
        pytest.skip("fmpy.build.build_platform_binary needs CMake")
    src_only = tmp_path / "UAV_sources.fmu"
    with zipfile.ZipFile(UAV) as zin, zipfile.ZipFile(src_only, "w") as zout:
        for item in zin.namelist():
            if not item.startswith("binaries/"):
                zout.writestr(item, zin.read(item))
    a = fly_fmu("hover_steps", fmu=src_only, mapping=UAV_MAP, duration=1.0, noise={})
    b = fly_fmu("hover_steps", fmu=UAV, mapping=UAV_MAP, duration=1.0, noise={})
    assert "compiled here from its sources" in a.meta.extra["plant"]
    np.testing.assert_allclose(a.S, b.S, rtol=0, atol=1e-9)
    with zipfile.ZipFile(src_only) as zf:  # the user's file is left as it was
        assert not any(n.startswith("binaries/") for n in zf.namelist())


# ====================================================================== errors
@needs_uav
def test_bad_mappings_name_the_fmus_variables(tmp_path: Path) -> None:
    base = json.loads(UAV_MAP.read_text())

    def plant(d: dict) -> None:
        p = tmp_path / "m.json"
        p.write_text(json.dumps(d))
        FmuPlant(UAV, p).close()

    d = json.loads(json.dumps(base))
    d["states"]["x"] = "posx"
    with pytest.raises(MappingError, match=r"'x' is mapped to 'posx', which UAV\.fmu does not have \(did you mean "
                                           r"'posX'.*\); its output/local variables are: batteryCharge, "
                                           r"currentPitch, .*posX, posY, posZ, velX"):
        plant(d)
    d = json.loads(json.dumps(base))
    d["inputs"]["thrust"] = "Quad.motorConstant"
    with pytest.raises(MappingError, match=r"'Quad\.motorConstant', which has causality 'parameter'.*its input "
                                           r"variables are: pitch, roll, throttle, yaw"):
        plant(d)
    d = json.loads(json.dumps(base))
    d["states"]["z"] = {"name": "posZ", "unit": "kg"}
    with pytest.raises(MappingError, match=r"'posZ' is in 'kg'.*cannot be converted to 'm'.*variables are: .*velZ"):
        plant(d)
    d = json.loads(json.dumps(base))
    d["states"]["z"] = {"name": "posZ", "unit": "furlong"}
    with pytest.raises(MappingError, match=r"'furlong', a unit quadflow cannot convert.*variables are: .*velZ"):
        plant(d)
    d = json.loads(json.dumps(base))
    d["states"]["w1"] = "posX"
    with pytest.raises(MappingError, match=r"states mixes .*give one of"):
        FmuMapping.from_dict(d, "mix")


@needs_uav
def test_a_flight_that_fails_midway_is_reported_once(tmp_path: Path, monkeypatch, capsys) -> None:
    from quadflow.cli import main

    real = FmuPlant.step

    def failing(self, u, dt):
        if self.time > 0.5:
            raise FMUError(f"{self.fmu_path}: step at t = {self.time:.6g} s failed; FMU log: [error] boom")
        return real(self, u, dt)

    monkeypatch.setattr(FmuPlant, "step", failing)
    rc = main(["identify", "--mission", "hover_steps", "--fmu", str(UAV), "--mapping", str(UAV_MAP),
               "--methods", "lsq,ekf", "--no-figures", "-o", str(tmp_path / "rep")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("error:") == 1 and "failed at t=0.5" in err and "boom" in err, err
    assert not (tmp_path / "rep").exists()


def test_a_failed_fit_is_reported_once_not_stacked(monkeypatch) -> None:
    """A method that fails part-way (states for only part of the flight, no estimate) gives its one failure, not a
    second one from scoring its partial states (issue 14: 'ekf indices: FAILED: states hold 256 rows ...')."""
    import dataclasses

    import quadflow.pipeline as pipeline
    from quadflow.identify.base import FitStatus

    real = pipeline.fit_method

    def fails_midway(flight, method, **kw):
        r = real(flight, "lsq", **kw)
        return dataclasses.replace(r, status=FitStatus.FAILED, message="diverged at step 256",
                                   states=r.states.iloc[:256])

    monkeypatch.setattr(pipeline, "fit_method", fails_midway)
    rep = pipeline.identify_flight(fly("paper", duration=6.0, seed=1), methods=["ekf"])
    text = pipeline.mission_text(rep)
    assert list(rep.failures) == [] and rep.indices == {} and "diverged at step 256" in text
    assert "rows but the flight has" not in text
