"""quadflow's PINN against DeepXDE (torch backend) on the same PINN inverse problem, at equal wall-clock budgets.

Same data, same model, same unknowns: each case is the paper mission flown by ``benchmarks/logpath.py``, written
as a tlog and read back with ``load_source`` (12 channels from the autopilot's estimate, noise estimated from the
data); the whole record (15 s) and a 3 s window of it (``WINDOW``: 5-8 s, figure-eight and yaw sweep).

- quadflow: ``quadflow.identify.fit(flight, "pinn")`` with ``PINNConfig()`` (told nothing: the five groups), its
  wall time ``w`` measured.
- DeepXDE 1.x (``DDE_BACKEND=pytorch``, float64): one network of time (the paper's 4 x 80 tanh, Glorot normal; the
  input mapped to [-1, 1] and the outputs, states in units of each channel's noise sigma, scaled to O(1) by the
  channel's spread, by DeepXDE's feature and output transforms), the physics residual
  ``ds/dt - QuadModel.f(s, u(t), theta)`` of all 12 states at ``N`` collocation points (``u(t)``: the recorded
  commands, zero-order hold; the residual of each state normalised by its spread over the half-record time scale),
  the data as one ``PointSetBC`` over the 12 channels in sigma units (the reader's noise estimate: the whitened MSE),
  the five groups as ``dde.Variable`` (their logs, started where quadflow's PINN starts: its least-squares estimate),
  trained with Adam (lr 1e-3) for 60 % of the budget ``w`` and L-BFGS for the rest (stopped by a callback when the
  budget is spent). ``--budget-factor`` gives DeepXDE a multiple of ``w``.
  One fixed set of weights (``PHYSICS_WEIGHT``), not tuned per case.

Scored against the truth kept by the harness: relative error of each group, reconstructed-state MAE (positions,
angles) against the true states, wall time. Writes ``benchmarks/results/peer_deepxde.json`` and ``.md``.

Usage: ``python benchmarks/bench_peer_deepxde.py [--seeds 1] [--budget-factor 1] [--windows full,3s]``
"""

from __future__ import annotations

import os

os.environ.setdefault("DDE_BACKEND", "pytorch")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import logpath as lp  # noqa: E402
from benchutil import machine, write_result  # noqa: E402

from quadflow.model import STATE_NAMES  # noqa: E402
from quadflow.params import GROUP_NAMES  # noqa: E402

WINDOW = (5.0, 8.0)
PHYSICS_WEIGHT = 1.0e2
ADAM_FRACTION = 0.6


def state_mae(case: lp.Case, fl: Any, t: np.ndarray, S: np.ndarray) -> dict[str, float]:
    """MAE of reconstructed states ``S`` (n, 12) at flight times ``t`` against the truth (as logpath.score)."""
    t_sim = fl.meta.segment[0] + t - case.boot_s
    ts, TS = case.truth_flight.t, case.truth_flight.S
    ok = (t_sim >= ts[0]) & (t_sim <= ts[-1])
    pos = np.column_stack([np.interp(t_sim[ok], ts, TS[:, j]) for j in range(3)])
    ang = np.column_stack([np.interp(t_sim[ok], ts, TS[:, j]) for j in (6, 7, 8)])
    dA = np.angle(np.exp(1j * (S[ok][:, [6, 7, 8]] - ang)))
    return {"position_m": float(np.mean(np.abs(S[ok][:, :3] - pos))), "angle_rad": float(np.mean(np.abs(dA)))}


def fit_deepxde(fl: Any, theta0: np.ndarray, budget_s: float, *, seed: int = 0) -> dict[str, Any]:
    """DeepXDE's PINN inverse problem on flight ``fl`` within ``budget_s`` seconds of wall time."""
    import deepxde as dde
    import torch

    from quadflow.identify.base import model_for

    t_start = time.perf_counter()
    dde.config.set_default_float("float64")
    dde.config.set_random_seed(seed)
    torch.set_num_threads(1)
    model = model_for(fl)
    t = fl.t - fl.t[0]
    T = float(t[-1])
    Y, sig = fl.observations(STATE_NAMES)
    spread = np.maximum(Y.std(axis=0), 1e-3)
    sig = np.maximum(sig, 1e-4 * spread)
    off = Y.mean(axis=0)
    U = torch.tensor(fl.U, dtype=torch.float64)
    dt = float(fl.dt)
    h = T / 2.0
    off_t = torch.tensor(off)
    sc_t = torch.tensor(spread)
    sig_t = torch.tensor(sig)
    geom = dde.geometry.TimeDomain(0.0, T)
    logv = [dde.Variable(float(np.log(theta0[i]))) for i in range(5)]

    def pde(x: Any, z: Any) -> list[Any]:
        """ds/dt - f(s, u(t), theta) per state, s = off + sigma z (z: the network's output), normalised."""
        idx = torch.clamp(torch.floor(x[:, 0] / dt + 1e-9).long(), 0, U.shape[0] - 1)
        th = torch.exp(torch.stack(logv))
        f = model.f(0.0, off_t + sig_t * z, U[idx], th)
        return [(dde.grad.jacobian(z, x, i=c, j=0)[:, 0] * sig_t[c] - f[:, c]) * (h / sc_t[c]) for c in range(12)]

    pts = t[:, None]
    # one PointSetBC for all 12 channels, in units of each channel's noise: the network's outputs are states in
    # sigma units (scaled to O(1) by their spread), so the data loss is the whitened MSE
    bcs = [dde.icbc.PointSetBC(pts, (Y - off) / sig, component=list(range(12)))]

    data = dde.data.PDE(geom, pde, bcs, num_domain=len(t), num_boundary=2, num_test=None)
    net = dde.nn.FNN([1] + [80] * 4 + [12], "tanh", "Glorot normal")
    net.apply_feature_transform(lambda x: 2.0 * x / T - 1.0)
    net.apply_output_transform(lambda x, y: (sc_t / sig_t) * y)
    weights = [PHYSICS_WEIGHT] * 12 + [1.0]
    m = dde.Model(data, net)

    class Budget(dde.callbacks.Callback):
        def __init__(self, until: float) -> None:
            super().__init__()
            self.until = until

        def on_epoch_end(self) -> None:
            if time.perf_counter() >= self.until:
                self.model.stop_training = True

    setup_s = time.perf_counter() - t_start
    adam_until = t_start + ADAM_FRACTION * budget_s
    m.compile("adam", lr=1e-3, loss_weights=weights, external_trainable_variables=logv)
    m.train(iterations=10**7, callbacks=[Budget(adam_until)], display_every=10**7, verbose=0)
    adam_steps = int(m.train_state.step)
    dde.optimizers.config.set_LBFGS_options(maxiter=10**6)
    dde.optimizers.config.LBFGS_options["iter_per_step"] = 10
    dde.optimizers.config.LBFGS_options["fun_per_step"] = 13
    lbfgs_steps = 0
    if time.perf_counter() < t_start + budget_s:
        m.compile("L-BFGS", loss_weights=weights, external_trainable_variables=logv)
        m.train(callbacks=[Budget(t_start + budget_s)], display_every=10**7, verbose=0)
        lbfgs_steps = int(m.train_state.step) - adam_steps
    theta = np.exp(np.array([float(v.detach()) for v in logv]))
    S = off + sig * np.asarray(m.predict(pts))
    return {"theta": theta.tolist(), "t": t, "S": np.asarray(S), "wall_s": time.perf_counter() - t_start,
            "setup_s": setup_s, "adam_steps": adam_steps, "lbfgs_iterations": lbfgs_steps, "network": "4x80 tanh",
            "collocation": len(t), "physics_weight": PHYSICS_WEIGHT, "dde_version": dde.__version__}


def one_case(seed: int, folder: Path, windows: list[str], factors: list[float]) -> list[dict[str, Any]]:
    from quadflow.identify import fit
    from quadflow.pipeline import load_source

    case = lp.make_case(seed, "tlog", folder, vehicle="paper", velocities="noisy")
    full = load_source(case.path)[0]
    tg = case.truth.groups()
    rows = []
    for w in windows:
        fl = full if w == "full" else full.slice(*WINDOW)
        t0 = time.perf_counter()
        r = fit(fl, "pinn")
        wq = time.perf_counter() - t0
        sc = lp.score(r, case, fl)
        q = {"groups_rel": {g: sc.groups[g]["rel"] for g in GROUP_NAMES},
             "groups_z": {g: sc.groups[g]["z"] for g in GROUP_NAMES},
             "state_mae": sc.state_mae, "wall_s": wq, "status": sc.status}
        th0 = np.asarray(fit(fl, "lsq").theta, float)  # where quadflow's PINN starts (PINNConfig.init="lsq")
        for fac in factors:
            d = fit_deepxde(fl, th0, fac * wq, seed=seed)
            th = np.asarray(d["theta"])
            peer = {"groups_rel": dict(zip(GROUP_NAMES, ((th - tg) / tg).tolist())),
                    "state_mae": state_mae(case, fl, d["t"], d["S"]), "wall_s": d["wall_s"],
                    **{k: d[k] for k in ("setup_s", "adam_steps", "lbfgs_iterations", "network", "collocation",
                                         "physics_weight", "dde_version")}}
            row = {"seed": seed, "window": w, "duration_s": float(fl.duration), "budget_factor": fac,
                   "quadflow": q, "deepxde": peer, "theta_start": th0.tolist()}
            rows.append(row)
            print(f"s{seed} {w} x{fac}: quadflow {wq:.1f}s worst {max(abs(v) for v in q['groups_rel'].values()):.3%}"
                  f" mae {q['state_mae']} | deepxde {d['wall_s']:.1f}s worst "
                  f"{max(abs(v) for v in peer['groups_rel'].values()):.3%} mae {peer['state_mae']} "
                  f"(adam {d['adam_steps']}, lbfgs {d['lbfgs_iterations']})", flush=True)
    case.path.unlink(missing_ok=True)
    return rows


def _rms(v: list[float]) -> float:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(math.sqrt(np.mean(np.square(v)))) if v else float("nan")


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for key in sorted({(r["window"], r["budget_factor"]) for r in rows}):
        rs = [r for r in rows if (r["window"], r["budget_factor"]) == key]
        s: dict[str, Any] = {"n": len(rs), "window": key[0], "budget_factor": key[1]}
        for who in ("quadflow", "deepxde"):
            s[who] = {"rms_rel": {g: _rms([r[who]["groups_rel"][g] for r in rs]) for g in GROUP_NAMES},
                      "mae_position_m": float(np.mean([r[who]["state_mae"].get("position_m", np.nan) for r in rs])),
                      "mae_angle_rad": float(np.mean([r[who]["state_mae"].get("angle_rad", np.nan) for r in rs])),
                      "wall_s": float(np.mean([r[who]["wall_s"] for r in rs]))}
            s[who]["worst_group_rms_rel"] = max(s[who]["rms_rel"].values())
        s["ratio_worst_group_error_deepxde_over_quadflow"] = (s["deepxde"]["worst_group_rms_rel"]
                                                              / s["quadflow"]["worst_group_rms_rel"])
        s["ratio_position_mae_deepxde_over_quadflow"] = s["deepxde"]["mae_position_m"] / s["quadflow"]["mae_position_m"]
        out[f"{key[0]}|x{key[1]:g}"] = s
    return out


def markdown(o: dict[str, Any]) -> str:
    L = ["# quadflow PINN vs DeepXDE (same inverse problem, equal wall budgets)", "",
         f"{o['date']}, {o['machine']['note']}. DeepXDE {o.get('dde_version', '?')}, torch backend, float64, one "
         "thread each.", "",
         "| window | budget | method | worst group RMS error | b/m | d·b/Jx | d·b/Jy | k/Jz | Jz/Jx "
         "| position MAE [mm] | angle MAE [mrad] | wall [s] |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in o["summary"].values():
        for who in ("quadflow", "deepxde"):
            q = s[who]
            L.append(f"| {s['window']} | x{s['budget_factor']:g} | {who} | {100 * q['worst_group_rms_rel']:.3f} % | "
                     + " | ".join(f"{100 * q['rms_rel'][g]:.3f} %" for g in GROUP_NAMES)
                     + f" | {1000 * q['mae_position_m']:.2f} | {1000 * q['mae_angle_rad']:.3f} | {q['wall_s']:.1f} |")
    L += ["", "Budget x1: DeepXDE trains for the wall time quadflow's fit took on the same flight (Adam 60 %, "
          "L-BFGS 40 %). RMS over the seeds; errors relative to the truth.", ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--windows", default="full,3s")
    ap.add_argument("--budget-factor", default="1,4", help="DeepXDE budgets as multiples of quadflow's wall time")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "peer_deepxde.json")
    a = ap.parse_args(argv)
    try:
        import deepxde  # noqa: F401
    except ImportError:
        print("DeepXDE is not installed: pip install -e '.[bench]' (DDE_BACKEND=pytorch)", file=sys.stderr)
        return 2
    import deepxde

    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-dde-") as tmp:
        for s in range(a.seeds):
            rows += one_case(s, Path(tmp), [w for w in a.windows.split(",") if w],
                             [float(x) for x in a.budget_factor.split(",") if x])
    o = {"benchmark": "bench_peer_deepxde", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
         "machine": machine(), "dde_version": deepxde.__version__, "window_3s": WINDOW,
         "summary": summarise(rows), "rows": rows, "elapsed_s": time.perf_counter() - t0}
    write_result(a.out, o, markdown(o))
    print(markdown(o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
