"""The EKF's numbers do not move under restructuring: two flights regenerated here and fitted, compared with the
numbers frozen in tests/data/ekf_equivalence.json (relative difference <= 1e-12 per quantity).

Frozen from the single-module ``quadflow/identify/ekf.py`` before it became the ``quadflow/identify/ekf/``
package (issue 13); the package reproduces them bit for bit on the compiled path (the numpy path within 2e-13).
Cases: the in-memory closed-loop flight of tests/test_ekf.py (6 s, x y z phi theta psi, m and d known) and the
log path (benchmarks/logpath.py: paper mission, written as an ArduPilot tlog with noisy velocities, read back;
m and d known; least squares gives the initial guess and the cross-check).

Each case also stores a fingerprint of its *inputs* (the flight's commands and observed channels) and the
least-squares groups the EKF started from: when those changed (a simulator, writer, reader or least-squares
change), the test says so instead of blaming the EKF. Regenerate, after checking why they changed, with
``python tests/test_ekf_equivalence.py --write``.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).resolve().parent / "data" / "ekf_equivalence.json"
MD = {"m": 0.65, "d": 0.165}
TOL = 1e-12


def _flight(case: str, folder: Path) -> Any:
    if case == "memory":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from test_ekf import make_flight

        return make_flight(seed=1)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import logpath

    from quadflow.pipeline import load_source

    c = logpath.make_case(0, "tlog", folder, vehicle="paper", velocities="noisy")
    flights = load_source(c.path)
    assert len(flights) == 1
    return flights[0]


def _fingerprint(fl: Any) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(fl.U).tobytes())
    for c in sorted(fl.observed_channels()):
        h.update(c.encode())
        h.update(np.ascontiguousarray(fl.observations((c,))[0]).tobytes())
    return h.hexdigest()


def _record(case: str, folder: Path) -> dict[str, Any]:
    from quadflow.identify import ekf

    fl = _flight(case, folder)
    r = ekf.fit(fl, known=MD)
    d = r.diagnostics
    st = r.states.drop(columns="t").to_numpy()
    lsq0 = d["initial_values"]
    return {
        "inputs": _fingerprint(fl),
        "initial_values": [lsq0[k] for k in sorted(lsq0)],
        "status": str(r.status.value),
        "params": [r.params[p].value for p in ("Jx", "Jy", "Jz", "b", "k")],
        "params_std": [r.params[p].std for p in ("Jx", "Jy", "Jz", "b", "k")],
        "theta": [float(v) for v in r.theta],
        "theta_cov": np.asarray(r.theta_cov).ravel().tolist(),
        "param_log_cov": np.asarray(d["param_log_cov"]).ravel().tolist(),
        "nis_mean": float(d["nis_mean"]),
        "nis_sum": float(np.sum(d["nis"])),
        "log_likelihood": float(d["log_likelihood"]),
        "process_noise_density": list(d["process_noise"]["density"].values()),
        "states_rows": st[[0, st.shape[0] // 2, -1]].ravel().tolist(),
        "states_sums": st.sum(axis=0).tolist(),
    }


def _rel(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return float("inf")
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


@pytest.fixture(scope="module")
def frozen() -> dict[str, Any]:
    return json.loads(FIXTURE.read_text())


@pytest.mark.parametrize("case", ["memory", "tlog"])
def test_estimates_equal_the_frozen_numbers(case, frozen, tmp_path):
    ref = frozen["cases"][case]
    got = _record(case, tmp_path)
    assert got["inputs"] == ref["inputs"], (
        f"the {case} flight itself changed (simulator, writer or reader), not the EKF: check why, then regenerate "
        "with python tests/test_ekf_equivalence.py --write")
    assert _rel(got["initial_values"], ref["initial_values"]) <= TOL, (
        "the EKF's initial guess (least squares) changed, not the EKF: check why, then regenerate")
    assert got["status"] == ref["status"]
    bad = {k: _rel(got[k], ref[k]) for k in ref if k not in ("inputs", "status", "initial_values")}
    assert max(bad.values()) <= TOL, {k: v for k, v in bad.items() if v > TOL}


if __name__ == "__main__":  # python tests/test_ekf_equivalence.py --write
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_ekf_equivalence.py --write  (re-freezes the numbers)")
    with tempfile.TemporaryDirectory() as tmp:
        cases = {c: _record(c, Path(tmp)) for c in ("memory", "tlog")}
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps({"note": "EKF numbers frozen before the ekf.py -> ekf/ split (issue 13); see "
                                           "tests/test_ekf_equivalence.py", "cases": cases}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")
