"""The rotational estimator's numbers do not move under restructuring: a simulated DataFlash log regenerated here
and fitted twice, compared with the numbers frozen in tests/data/rotation_equivalence.json (relative difference
<= 1e-12 per number).

The log is a shorter version of tests/test_rotation.py's: the paper mission with a multisine excitation flown at
200 Hz on the Python plant with a 30 ms motor lag and a 4-step delay (20 s instead of 40 s), ArduPilot quad X,
written with realistic message rates (IMU 200 Hz, motors / attitude 50 Hz, position 10 Hz) and read back. Cases:
``auto`` (default settings) and ``iv`` (``estimator="iv"``: two-stage least squares on the rate set-points), a few
seconds each.

Compared: the status, the groups with their sigmas and statuses, ``theta`` / ``theta_cov``, and every numeric
leaf of the diagnostics (per top-level key: axes, lag and delay, band, prediction gate, instruments, ...), plus
the band rule and the chosen streams as text. The log's content (commands, observations and every native-rate
stream) is fingerprinted, so that a simulator, writer or reader change is reported as such. Regenerate, after
checking why the numbers changed, with ``python tests/test_rotation_equivalence.py --write``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest
from test_lsq_equivalence import compare, fingerprint, group_record, numbers

FIXTURE = Path(__file__).resolve().parent / "data" / "rotation_equivalence.json"
CASES = {"auto": {"estimator": "auto"}, "iv": {"estimator": "iv"}}
TEXT_KEYS = ("gyro_source", "command_source")


def make_log(folder: Path) -> Any:
    from quadflow.control import Excitation
    from quadflow.params import ARDUPILOT_QUAD_X
    from quadflow.sources.cosim import PythonPlant, fly
    from quadflow.sources.logs import read_log
    from quadflow.writers import write_dataflash

    fl = fly("paper", plant=PythonPlant(motor_lag=0.03, delay_steps=4), layout=ARDUPILOT_QUAD_X, dt=0.005,
             duration=20.0, excitation=Excitation(amplitude=0.02, f_min=0.3, f_max=8.0, t_start=1.0, seed=1))
    p = folder / "sim.bin"
    write_dataflash(fl, p, message_rates={"RCOU": 50, "ATT": 50, "RATE": 50, "XKF1": 10, "POS": 10, "CTUN": 10})
    flights = read_log(p, min_segment=5)
    assert len(flights) == 1
    return flights[0]


def record(flight: Any, case: str) -> dict[str, Any]:
    from quadflow.identify import fit

    r = fit(flight, "rotation", config=dict(CASES[case]))
    d = r.diagnostics
    out = {"inputs": fingerprint(flight), **group_record(r)}
    out["text"].update({k: str(d[k]) for k in TEXT_KEYS})
    out["text"]["band_rule"] = str(d["band_rule"]["rule"])
    out.update({f"diagnostics {k}": numbers(d[k]) for k in sorted(d) if k != "config"})
    return out


@pytest.fixture(scope="module")
def frozen() -> dict[str, Any]:
    return json.loads(FIXTURE.read_text())


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Any:
    return make_log(tmp_path_factory.mktemp("roteq"))


@pytest.mark.parametrize("case", list(CASES))
def test_estimates_equal_the_frozen_numbers(case, flight, frozen):
    compare(record(flight, case), frozen["cases"][case], f"simulated DataFlash ({case})",
            "tests/test_rotation_equivalence.py")


if __name__ == "__main__":  # python tests/test_rotation_equivalence.py --write
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_rotation_equivalence.py --write  (re-freezes the numbers)")
    with tempfile.TemporaryDirectory() as tmp:
        fl = make_log(Path(tmp))
        cases = {c: record(fl, c) for c in CASES}
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps({"note": "rotational-estimator numbers frozen during issue 13; see "
                                           "tests/test_rotation_equivalence.py", "cases": cases}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")
