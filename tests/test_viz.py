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


def test_pinn_loss_figure_draws_every_loss_term(tmp_path):
    """The PINN's history is one table per training stage (columns ``history_columns``): a curve per loss term."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from quadflow.identify.base import make_result
    from quadflow.viz import plot_loss_history

    f = fly("paper", duration=2.0, seed=0)
    cols = ["iteration", "total", "data", "physics", "continuity", "gamma"]
    hist = {"fit": np.column_stack([np.arange(5), np.linspace(5, 1, 5), np.ones(5), np.full(5, 0.1),
                                    np.full(5, 0.01), np.zeros(5)]),
            "lbfgs": np.column_stack([np.arange(3), np.linspace(1, 0.5, 3), np.ones(3), np.full(3, 0.05),
                                      np.full(3, 0.001), np.ones(3)])}
    th = np.array([5.38, 19.25, 23.1, 1.33, 1.5])
    r = make_result("pinn", f, th, None, np.zeros((f.n, 12)), known={}, status="converged", message="",
                    diagnostics={"history": hist, "history_columns": cols})
    fig, ax = plt.subplots()
    plot_loss_history(r, ax)
    labels = sorted(line.get_label() for line in ax.get_lines() if not line.get_label().startswith("_"))
    assert labels == ["continuity", "data", "physics", "total"]
    assert all(len(line.get_xdata()) == 8 for line in ax.get_lines() if line.get_label() == "total")
    plt.close(fig)
