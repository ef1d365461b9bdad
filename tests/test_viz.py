"""Figures: drawn for the outputs a flight has, never a crash on a log without positions."""

from __future__ import annotations

import numpy as np
import pytest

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


def _free_run(flight, y_phi):
    """An LSQ-like result whose states are a free run (states_kind free_run) with roll ``y_phi``."""
    from quadflow.identify.base import make_result

    S = flight.S.copy()
    S[:, flight.states.columns.get_loc("phi")] = y_phi
    th = np.array([5.38, 19.25, 23.1, 1.33, 1.5])
    return make_result("lsq", flight, th, None, S, known={}, status="converged", message="",
                       states_kind="free_run")


@pytest.mark.parametrize("tail", ["grows", "inf", "nan"])
def test_error_panels_stay_useful_when_the_free_run_diverges(tail):
    """Figures 6-8: an open-loop free run that runs away (to 1e6 rad, inf or NaN) is drawn up to where it leaves
    the reference's range, marked there, and both panels are scaled to what is drawn: non-empty, not flattened."""
    from quadflow.viz import _figure, divergence_index, plot_output

    f = fly("paper", duration=6.0, seed=0)
    ref = f.S[:, f.states.columns.get_loc("phi")]
    span = float(np.ptp(ref))
    t = f.t - f.t[0]
    y = ref + 0.02 * span * (np.exp(2.0 * t) - 1.0)  # leaves the frame after ~2 s, reaches ~1e3 span by 6 s
    k_out = int(np.argmax(y > ref.max() + 0.5 * span))
    if tail != "grows":
        y[k_out + 5:] = np.inf if tail == "inf" else np.nan
    assert divergence_index(y, ref) == k_out and 50 < k_out < f.n - 50
    _, axes = _figure((7, 5), 2, sharex=True)
    ax0, ax1 = plot_output(f, {"lsq": _free_run(f, y)}, "phi", axes)
    for ax in (ax0, ax1):
        lo, hi = ax.get_ylim()
        assert np.isfinite(lo) and np.isfinite(hi) and 0 < hi - lo < 5 * 2.0 * span, (lo, hi, span)
        (line,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("LSQ")]
        yd = np.asarray(line.get_ydata(), dtype=float)
        inside = np.isfinite(yd) & (yd >= lo) & (yd <= hi)
        assert inside.sum() >= 0.9 * k_out  # the drawn free run (its error) is in view, not off the panel
        assert np.ptp(yd[inside]) > 0.1 * (hi - lo)  # and not a flat line at the panel's scale
        # the divergence is marked where it happens
        assert any(np.allclose(ln.get_xdata(), f.t[k_out]) for ln in ax.get_lines() if ln.get_linestyle() == "--")
    assert f"diverges at {f.t[k_out]:.1f} s" in ax0.get_legend().get_texts()[-1].get_text()


def test_error_panel_says_so_when_nothing_can_be_compared():
    from quadflow.viz import _figure, plot_output

    f = fly("paper", duration=2.0, seed=0)
    y = np.full(f.n, np.nan)  # a free run that is not finite from its first sample
    _, axes = _figure((7, 5), 2, sharex=True)
    _, ax1 = plot_output(f, {"lsq": _free_run(f, y)}, "phi", axes)
    assert any("no estimate" in tx.get_text() for tx in ax1.texts)
