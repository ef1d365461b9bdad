"""The PINN's estimates and standard deviations are unchanged by restructuring: one small fit (the paper mission's
4-7.5 s segment in-process, a small training budget, CPU, one torch thread) against numbers frozen in
``tests/data/pinn_equivalence.json`` from the single-module ``identify/pinn.py`` before it was split (issue 13).

The tolerance is 1e-9 relative: on one machine the fit is bit-reproducible (two runs of the same code gave equal
arrays), and the only intended numerical change of the split -- the one sensitivity core in place of the PINN's
complex-step Jacobians, equal to ~1e-16 -- moves the estimates by far less. A different CPU or torch build may
round the network training differently (L-BFGS amplifies that): regenerate the fixture with ``--regenerate`` only
after checking that a change is intended (``python tests/test_pinn_equivalence.py --regenerate``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from quadflow.identify import pinn
from quadflow.identify.pinn import PINNConfig

cosim = pytest.importorskip("quadflow.sources.cosim")

FIXTURE = Path(__file__).resolve().parent / "data" / "pinn_equivalence.json"
RTOL = 1e-9
CONFIG = {"pretrain_iters": 60, "ramp_levels": 2, "ramp_iters": 20, "lbfgs_iters": 60, "refit_iters": 20}


def _run() -> dict:
    flight = cosim.fly(mission="paper", seed=3, duration=7.5).slice(4.0, 7.5)
    before = torch.get_num_threads()
    r = pinn.fit(flight, config=PINNConfig.fast(**CONFIG, device="cpu", num_threads=1))
    assert torch.get_num_threads() == before
    return {"status": str(r.status), "theta": r.theta.tolist(), "std": np.sqrt(np.diag(r.theta_cov)).tolist(),
            "theta_pinn": list(r.diagnostics["theta_pinn"]), "theta_init": list(r.diagnostics["theta_init"]),
            "states_mean": r.states.to_numpy()[:, 1:].mean(axis=0).tolist()}


def test_estimates_and_sigma_equal_the_frozen_fixture():
    want = json.loads(FIXTURE.read_text())
    got = _run()
    assert got["status"] == want["status"]
    for key in ("theta_init", "theta_pinn", "theta", "std", "states_mean"):
        g, w = np.asarray(got[key]), np.asarray(want[key])
        rel = np.abs(g - w) / np.maximum(np.abs(w), 1e-12)
        assert np.all(rel <= RTOL), f"{key}: relative differences {rel} > {RTOL:g} (got {g.tolist()})"


if __name__ == "__main__" and "--regenerate" in sys.argv:
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps({"comment": "frozen by tests/test_pinn_equivalence.py --regenerate", **_run()},
                                  indent=1) + "\n")
    print(f"wrote {FIXTURE}")
