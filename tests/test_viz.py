"""Figures: drawn for the outputs a flight has, never a crash on a log without positions."""

from __future__ import annotations

import numpy as np

from quadflow.flight import Flight, FlightMeta
from quadflow.identify import fit
from quadflow.sources.cosim import fly
from quadflow.viz import mission_figures


def test_mission_figures_skip_outputs_the_flight_lacks(tmp_path):
    sim = fly("paper", duration=4.0, seed=0, noise={"phi": 0.01, "theta": 0.01, "psi": 0.01, "w1": 0.01,
                                                      "w2": 0.01, "w3": 0.01})
    states = sim.states.copy()
    states.loc[:, ["x", "y", "z", "vx", "vy", "vz"]] = np.nan  # a log whose position estimate was invalid
    meta = FlightMeta(**{**{k: getattr(sim.meta, k) for k in sim.meta.__dataclass_fields__},
                         "state_source": "autopilot_estimate", "true_params": None})
    log_like = Flight(sim.t, sim.inputs, states, None, meta)
    r = fit(log_like, "lsq")
    paths = mission_figures(log_like, {"lsq": r}, tmp_path / "figures")
    names = sorted(p.name for p in paths)
    assert names == ["fig6_phi.png", "fig7_theta.png", "fig8_psi.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
