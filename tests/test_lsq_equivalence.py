"""Least squares' numbers do not move under restructuring: two flights regenerated here and fitted, compared with the
numbers frozen in tests/data/lsq_equivalence.json (relative difference <= 1e-12 per number).

Cases (each about a second):

- ``memory``: the paper mission flown in-process (``cosim.fly("paper", seed=0)``: 15 s at 100 Hz, 0.05 m /
  0.01 rad noise), default settings, nothing known;
- ``tlog``: the log path (benchmarks/logpath.py: the paper mission written as an ArduPilot tlog with noisy
  velocities, read back), m and d known.

Compared: the status, the five groups with their sigmas and statuses, ``theta`` / ``theta_cov``, the linear
estimate and its covariance, the drag nuisance, the chosen windows, the residual and free-run figures and the
reported states. Each case also stores a fingerprint of its *inputs* (the flight's commands and observed
channels): when that changed (a simulator, writer or reader change), the test says so instead of blaming least
squares. Regenerate, after checking why the numbers changed, with ``python tests/test_lsq_equivalence.py --write``.
The helpers here are shared with tests/test_rotation_equivalence.py.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).resolve().parent / "data" / "lsq_equivalence.json"
MD = {"m": 0.65, "d": 0.165}
TOL = 1e-12
CASES = ("memory", "tlog")


# ------------------------------------------------------------------ helpers (also used by the rotation test)

def fingerprint(fl: Any) -> str:
    """SHA-256 of what an identifier sees: the commands, every observed channel and every native-rate stream."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(fl.t).tobytes())
    h.update(np.ascontiguousarray(fl.U).tobytes())
    for c in sorted(fl.observed_channels()):
        h.update(c.encode())
        h.update(np.ascontiguousarray(fl.observations((c,))[0]).tobytes())
    for name in sorted(fl.streams or {}):
        s = fl.streams[name]
        h.update(name.encode())
        h.update(np.ascontiguousarray(s.t).tobytes())
        h.update(np.ascontiguousarray(s.v).tobytes())
    return h.hexdigest()


def numbers(v: Any) -> list[float]:
    """The numeric leaves of ``v`` (mappings in sorted key order), None as NaN; strings and bools are left out."""
    if v is None:
        return [math.nan]
    if isinstance(v, (bool, np.bool_, str)):
        return []
    if isinstance(v, (int, float, np.integer, np.floating)):
        return [float(v)]
    if isinstance(v, dict):
        return [x for k in sorted(v, key=str) for x in numbers(v[k])]
    if hasattr(v, "to_numpy"):
        v = v.to_numpy()
    if isinstance(v, (list, tuple, np.ndarray)):
        return [x for item in np.asarray(v, dtype=object).ravel().tolist() for x in numbers(item)]
    return []


def rel(a: Any, b: Any) -> float:
    """Largest element-wise relative difference; inf when shapes or NaN positions differ.

    Each element is compared relative to its own reference magnitude, floored at 1e-9 of the quantity's largest
    one (so that an exact zero of a covariance, or a round-off-level entry, does not demand 1e-12 of nothing)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
        return math.inf
    ok = ~np.isnan(b)
    if not ok.any():
        return 0.0
    scale = np.maximum(np.abs(b[ok]), max(1e-9 * float(np.max(np.abs(b[ok]))), 1e-300))
    return float(np.max(np.abs(a[ok] - b[ok]) / scale))


def compare(got: dict[str, Any], ref: dict[str, Any], what: str, script: str) -> None:
    """Assert that ``got`` reproduces ``ref``: the inputs first, then the texts exactly, then numbers within TOL."""
    assert got["inputs"] == ref["inputs"], (
        f"the {what} flight itself changed (simulator, writer or reader), not the identifier: check why, then "
        f"regenerate with python {script} --write")
    assert set(got) == set(ref), sorted(set(got) ^ set(ref))
    assert got["text"] == ref["text"], {k: (got["text"][k], v) for k, v in ref["text"].items()
                                        if got["text"].get(k) != v}
    bad = {k: rel(got[k], ref[k]) for k in ref if k not in ("inputs", "text")}
    assert max(bad.values()) <= TOL, {k: v for k, v in bad.items() if v > TOL}


def group_record(r: Any) -> dict[str, Any]:
    """The groups' values, sigmas and statuses, the raw vector and its covariance, the result's status."""
    return {
        "text": {"status": str(r.status.value),
                 **{f"group {g}": str(e.status.value) for g, e in sorted(r.groups.items())}},
        "groups": [[e.value, e.std] for _, e in sorted(r.groups.items())],
        "theta": numbers(r.theta),
        "theta_cov": numbers(r.theta_cov),
    }


# ------------------------------------------------------------------ least squares

def _flight(case: str, folder: Path) -> Any:
    if case == "memory":
        from quadflow.sources import cosim

        return cosim.fly("paper", seed=0)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import logpath

    from quadflow.pipeline import load_source

    c = logpath.make_case(0, "tlog", folder, vehicle="paper", velocities="noisy")
    flights = load_source(c.path)
    assert len(flights) == 1
    return flights[0]


def record(case: str, folder: Path) -> dict[str, Any]:
    from quadflow.identify import lsq

    fl = _flight(case, folder)
    r = lsq.fit(fl, known=MD if case == "tlog" else None)
    d = r.diagnostics
    st = r.states.drop(columns="t").to_numpy()
    out = {"inputs": fingerprint(fl), **group_record(r)}
    out["text"]["linear_names"] = " ".join(d["linear_names"])
    out.update({
        "linear_estimate": numbers(d["linear_estimate"]),
        "linear_cov": numbers(d["linear_cov"]),
        "drag": numbers(d["drag"]),
        "windows_s": numbers(d["windows_s"]),
        "residual_rms": numbers(d["residual_rms"]),
        "condition": numbers(d["condition"]),
        "free_run_rms": numbers(d["free_run_rms"]),
        "states_rows": st[[0, st.shape[0] // 2, -1]].ravel().tolist(),
        "states_sums": st.sum(axis=0).tolist(),
    })
    return out


@pytest.fixture(scope="module")
def frozen() -> dict[str, Any]:
    return json.loads(FIXTURE.read_text())


@pytest.mark.parametrize("case", CASES)
def test_estimates_equal_the_frozen_numbers(case, frozen, tmp_path):
    compare(record(case, tmp_path), frozen["cases"][case], case, "tests/test_lsq_equivalence.py")


def test_the_comparison_can_fail(frozen):
    """The check is not vacuous: a change of the smallest sigma by 1e-11 relative, a status, or the inputs, is
    caught."""
    ref = frozen["cases"]["memory"]
    moved = json.loads(json.dumps(ref))
    i = int(np.argmin([s for _, s in moved["groups"]]))
    moved["groups"][i][1] *= 1 + 1e-11
    with pytest.raises(AssertionError, match="groups"):
        compare(moved, ref, "memory", "x")
    with pytest.raises(AssertionError, match="status"):
        compare({**ref, "text": {**ref["text"], "status": "not_converged"}}, ref, "memory", "x")
    with pytest.raises(AssertionError, match="flight itself changed"):
        compare({**ref, "inputs": "0" * 64}, ref, "memory", "x")


if __name__ == "__main__":  # python tests/test_lsq_equivalence.py --write
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_lsq_equivalence.py --write  (re-freezes the numbers)")
    with tempfile.TemporaryDirectory() as tmp:
        cases = {c: record(c, Path(tmp)) for c in CASES}
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps({"note": "least-squares numbers frozen during issue 13; see "
                                           "tests/test_lsq_equivalence.py", "cases": cases}, indent=1) + "\n")
    print(f"wrote {FIXTURE}")
